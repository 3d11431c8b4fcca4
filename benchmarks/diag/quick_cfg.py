"""Quick tracking figures (held-out episodes, K = 10) of a checkpoint with FilterConfig fields changed
at test time only (the weights unchanged).

Prints the changes and the visible position error, re-attachment rate, false files per step,
imagination hit rate, number of re-attachment events and ELBO per step.

    python benchmarks/diag/quick_cfg.py checkpoints/branching_sprites.pt --set match_distance_scale=0.1
    python benchmarks/diag/quick_cfg.py --episodes 50 --particles 1                  # other sizes
    python benchmarks/diag/quick_cfg.py --seed 30000 --episodes 100                  # validation episodes (not the held-out test seeds)
    python benchmarks/diag/quick_cfg.py maze --env swb/Maze-v0 --steps 100           # another world (random actions fed)
"""
import torch

from torchrl_swb.evaluate import heldout_episodes, tracking_figures

from common import add_episode_args, add_filter_args, add_model_arg, apply_filter_args, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    add_episode_args(p, episodes=20)
    p.add_argument("--particles", type=int, default=10, help="K (default 10)")
    p.add_argument("--env", default="swb/BranchingSprites-NoSpawn2-v0", help="the world (default No-Spawn-2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    m = load_model(args.model)
    changes = apply_filter_args(m, args)
    eps = heldout_episodes(args.env, num_episodes=args.episodes, steps=args.steps, image_size=m.config.image_size,
                           seed=args.seed)
    f = tracking_figures(m, eps, num_particles=args.particles)
    print(changes, {k: round(v, 3) for k, v in f.items() if k in (
        "visible_position_error", "reattachment_rate", "false_files_per_step", "imagination_hit_rate",
        "num_reattachment_events", "elbo_per_step")})


if __name__ == "__main__":
    main()
