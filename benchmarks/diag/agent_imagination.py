"""How far the imagined agent lands from the true one after k steps under the recorded actions.

What a planner needs of an action-conditioned world model: filter a held-out episode to step t,
imagine k = 1..H prior steps with the actions actually taken, and compare the file that held the
agent at t (the visible file nearest the agent, per particle) with the agent's true position at
t + k. Prints the particle-weighted mean distance per k and the share within 0.1 (a maze cell is
0.31 wide), beside the same for a constant prediction (the agent's position at t).

    python benchmarks/diag/agent_imagination.py checkpoints/maze.pt --env swb/Maze-v0 --seed 30000 --episodes 20
"""
import torch

from torchrl_swb import keys
from torchrl_swb.evaluate import heldout_episodes

from common import add_episode_args, add_model_arg, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_episode_args(p, episodes=20)
    p.add_argument("--env", default="swb/Maze-v0")
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--particles", type=int, default=10)
    p.add_argument("--every", type=int, default=5, help="imagine from every n-th step")
    p.add_argument("--agent", type=int, default=0, help="ground-truth index of the agent")
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model).eval()
    eps = heldout_episodes(args.env, num_episodes=args.episodes, steps=args.steps, image_size=m.config.image_size,
                           seed=args.seed)
    g = torch.Generator().manual_seed(0)
    E, T = eps.batch_size
    H = args.horizon
    dist = [[] for _ in range(H)]
    const = [[] for _ in range(H)]
    with torch.no_grad():
        belief = m.init_belief((E,), args.particles)
        for t in range(T - H):
            belief, _ = m.filter_step(belief, eps["pixels"][:, t], eps["action"][:, t], generator=g)
            if t < 10 or t % args.every:
                continue
            gt = eps["gt_position"][:, :, args.agent]  # [E, T, 2]
            files = belief[keys.FILES]
            d0 = (files[keys.POSITION] - gt[:, t, None, None]).norm(dim=-1)  # [E, K, N]
            d0 = torch.where(files[keys.VISIBLE] & (files[keys.ID] > 0), d0, torch.full_like(d0, 1e9))
            slot = d0.argmin(-1)  # [E, K]
            acts = eps["action"][:, t + 1:t + 1 + H]  # a_t .. a_{t+H-1} (the episodes store a_{t-1} at t)
            fut, _ = m.generate(belief, H, acts, generator=g, render=False)  # [E, H, K]
            w = torch.softmax(belief[keys.LOG_WEIGHTS], -1)
            for k in range(H):
                pos = fut[:, k][keys.FILES][keys.POSITION].gather(-2, slot[..., None, None].expand(-1, -1, 1, 2))[..., 0, :]
                d = (pos - gt[:, t + 1 + k, None]).norm(dim=-1)  # [E, K]
                dist[k].append((w * d).sum(-1))
                const[k].append((gt[:, t] - gt[:, t + 1 + k]).norm(dim=-1))
    for k in range(H):
        d, c = torch.cat(dist[k]), torch.cat(const[k])
        print(f"k={k + 1}: mean distance {d.mean():.3f} (constant {c.mean():.3f}), within 0.1 {(d < 0.1).float().mean():.3f} "
              f"(constant {(c < 0.1).float().mean():.3f}), n={d.numel()}")


if __name__ == "__main__":
    main()
