"""Per object: on how many of its visible steps does a *visible* file lie within a radius of it?

Filters held-out episodes (random actions fed) and, per ground-truth object j, reports the
particle-weighted share of j's visible steps on which some visible file is within ``--radius`` of
it, and the share on which the nearest file (visible or not) is. The figure the Food Chase notes
use for the food (0.04), here for every world and object.

    python benchmarks/diag/object_coverage.py maze --env swb/Maze-v0 --seed 30000 --episodes 20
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
    p.add_argument("--particles", type=int, default=10)
    p.add_argument("--radius", type=float, default=0.1)
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model).eval()
    eps = heldout_episodes(args.env, num_episodes=args.episodes, steps=args.steps, image_size=m.config.image_size,
                           seed=args.seed)
    E, T = eps.batch_size
    J = eps["gt_position"].shape[2]
    g = torch.Generator().manual_seed(0)
    vis_hit, any_hit, count = torch.zeros(J), torch.zeros(J), torch.zeros(J)
    with torch.no_grad():
        b = m.init_belief((E,), args.particles)
        for t in range(T):
            a = eps["action"][:, t] if m.config.num_actions > 0 else None
            b, _ = m.filter_step(b, eps["pixels"][:, t], a, generator=g)
            f = b[keys.FILES]
            w = torch.softmax(b[keys.LOG_WEIGHTS], -1)  # [E, K]
            d = (f[keys.POSITION][:, :, None] - eps["gt_position"][:, t, None, :, None]).norm(dim=-1)  # [E, K, J, N]
            active = (f[keys.ID] > 0)[:, :, None]
            near = (d < args.radius) & active
            hv = (near & f[keys.VISIBLE][:, :, None]).any(-1).float()  # [E, K, J]
            ha = near.any(-1).float()
            on = eps["gt_visible"][:, t]  # [E, J]
            vis_hit += ((w[..., None] * hv).sum(1) * on).sum(0)
            any_hit += ((w[..., None] * ha).sum(1) * on).sum(0)
            count += on.float().sum(0)
    for j in range(J):
        print(f"object {j}: visible file within {args.radius} on {vis_hit[j] / count[j]:.3f} of its {int(count[j])} "
              f"visible steps; any file {any_hit[j] / count[j]:.3f}")


if __name__ == "__main__":
    main()
