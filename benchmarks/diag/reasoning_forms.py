"""Can the reasoning classifier learn the label at all? Its forms on validation episodes of swb/MazeReasoning-v0.

The label (total value of the objects on goal cells) needs each object's position, value and whether
its cell is one of the episode's six random goal cells. Rows (the classifier of
``torchrl_swb.reasoning``, AdamW, the iterate of the best validation accuracy; training episodes
seeds 40000+, validation episodes 40150+, never the benchmark's test seeds 45000+):

    python benchmarks/diag/reasoning_forms.py --features truth-goals                 # true positions + values, the goal centres as context
    python benchmarks/diag/reasoning_forms.py --features truth-goals --file-context   # ... the context also given to every file's MLP
    python benchmarks/diag/reasoning_forms.py --features belief --model maze --kind swb --K 1 [--file-background]
    python benchmarks/diag/reasoning_forms.py --features belief --model FILE --kind aesmc --K 1
    python benchmarks/diag/reasoning_forms.py --features truth-image                 # true positions + values + the true background under each object
    python benchmarks/diag/reasoning_forms.py --features belief --model FILE --kind swb --K 1 --no-renders   # files without what the model draws for them

``--file-background`` appends to each SWB file the model's own encoding of the background under
it (z^bg rendered and cropped at the file's box by the background module's context CNN);
``--file-context`` gives every file's MLP its particle's (layer-normalised) context.
"""
import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from common import load_model, make_parser
from torchrl_swb import keys
from torchrl_swb.baselines.aesmc import AESMCWorldModel
from torchrl_swb.reasoning import BeliefClassifier, belief_dataset, fit_classifier, reasoning_episodes, truth_features
from torchrl_swb.reward import belief_features


class FileContextClassifier(BeliefClassifier):
    """BeliefClassifier whose file MLP also reads the particle's projected context."""

    def __init__(self, file_dim, context_dim, num_classes, hidden=128, context_width=64):
        super().__init__(file_dim, context_dim, num_classes, hidden=hidden, context_width=context_width)
        self.norm = nn.LayerNorm(context_dim)
        self.file_mlp = nn.Sequential(nn.Linear(file_dim + context_width, hidden), nn.ReLU(), nn.Linear(hidden, hidden))

    def forward(self, td):
        x, m = td["x"].float(), td["mask"].unsqueeze(-1).float()
        c = self.context(self.norm(td["context"].float()))
        x = torch.cat((x, c.unsqueeze(-2).expand(*x.shape[:-1], c.shape[-1])), -1)
        h = (self.file_mlp(x) * m).sum(-2) / m.sum(-2).clamp_min(1.0)
        return self.out(self.particle_mlp(torch.cat([h, c, td["log_weights"].softmax(-1).unsqueeze(-1)], -1)).mean(-2))


def goal_centres(n: int, seed: int) -> torch.Tensor:
    env = gym.make("swb/MazeReasoning-v0", max_steps=2)
    try:
        rows = []
        for e in range(n):
            env.reset(seed=seed + e)
            core = env.unwrapped
            rows.append(np.sort(core.cell_position[core.goals].reshape(-1)))
    finally:
        env.close()
    return torch.as_tensor(np.stack(rows), dtype=torch.float32)


def truth_with_goals(eps: TensorDict, goals: torch.Tensor) -> TensorDict:
    v = nn.functional.one_hot(eps["value"].clamp_min(0), 4).float()
    x = torch.cat((eps["gt_position"].float(), v), -1).unsqueeze(2)  # [E, T, 1, J, 6]
    E, T, _, J, _ = x.shape
    return TensorDict({"x": x, "mask": torch.ones(E, T, 1, J, dtype=torch.bool),
                       "context": goals[:, None, None].expand(E, T, 1, goals.shape[-1]).clone(),
                       "log_weights": torch.zeros(E, T, 1)}, [E, T])


@torch.no_grad()
def with_background_under_files(model, pixels: torch.Tensor, K: int, seed: int) -> TensorDict:
    """belief_dataset's steps with each file's background encoding appended (one batch of episodes)."""
    E, T = pixels.shape[:2]
    g = torch.Generator().manual_seed(seed)
    belief, steps = model.init_belief((E,), K), []
    none = None if model.config.num_actions == 0 else torch.zeros(E, dtype=torch.long)  # the reasoning walkers take no action
    for t in range(T):
        belief, _ = model.filter_step(belief, pixels[:, t], none, generator=g)
        f = belief_features(model, belief)
        files = belief[keys.FILES]
        image = model.background.render(belief[keys.BACKGROUND])
        under = model.background.context(image, files[keys.POSITION], files[keys.SCALE])
        steps.append(TensorDict({"x": torch.cat((f.x, under), -1).half(), "mask": f.mask, "context": f.context.half(),
                                 "log_weights": belief["log_weights"]}, batch_size=[E]))
    return torch.stack(steps, 1)


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--features", choices=("truth-goals", "truth-image", "belief"), required=True)
    p.add_argument("--model", default="maze")
    p.add_argument("--kind", choices=("swb", "aesmc"), default="swb")
    p.add_argument("--K", type=int, default=1)
    p.add_argument("--file-background", action="store_true")
    p.add_argument("--file-context", action="store_true")
    p.add_argument("--no-renders", action="store_true", help="belief files without the rendered background under them and their glimpse colour")
    p.add_argument("--train-episodes", type=int, default=150)
    p.add_argument("--val-episodes", type=int, default=30)
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    tr = reasoning_episodes(args.train_episodes, 60, seed=40000)
    va = reasoning_episodes(args.val_episodes, 60, seed=40000 + args.train_episodes)
    if args.features == "truth-goals":
        ftr = truth_with_goals(tr, goal_centres(args.train_episodes, 40000))
        fva = truth_with_goals(va, goal_centres(args.val_episodes, 40000 + args.train_episodes))
    elif args.features == "truth-image":
        ftr, fva = truth_features(tr), truth_features(va)  # the benchmark's ceiling: the true background under each object
    else:
        model = (load_model(args.model) if args.kind == "swb" else AESMCWorldModel.load(args.model)).eval()
        if args.file_background:
            ftr = with_background_under_files(model, tr["pixels"], args.K, 0)
            fva = with_background_under_files(model, va["pixels"], args.K, 1)
        else:
            ftr = belief_dataset(model, tr["pixels"], num_particles=args.K, progress=False,
                                 read_renders=not args.no_renders)
            fva = belief_dataset(model, va["pixels"], num_particles=args.K, progress=False, seed=1,
                                 read_renders=not args.no_renders)
    cls = FileContextClassifier if args.file_context else BeliefClassifier
    accs = []
    for s in range(args.seeds):
        torch.manual_seed(s)
        clf = cls(ftr["x"].shape[-1], ftr["context"].shape[-1], 13)
        r = fit_classifier(clf, ftr, tr["label"], fva, va["label"], iterations=args.iterations, seed=s, progress=False)
        accs.append(r["accuracy"])
    print(f"{args.features} ({args.kind if args.features == 'belief' else 'truth'}, K {args.K}, file_background "
          f"{args.file_background}, file_context {args.file_context}, renders {not args.no_renders}, {args.iterations} steps): validation accuracy "
          f"{np.round(accs, 3).tolist()}, majority {r['majority_accuracy']:.3f}")


if __name__ == "__main__":
    main()
