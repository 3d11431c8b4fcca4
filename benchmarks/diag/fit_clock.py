"""Give a sprites model an appearance clock and fit it (torchrl_swb.refit.fit_appearance_clock), then save.

    python benchmarks/diag/fit_clock.py branching_sprites_colour --out outputs/clock/c64.pt   # what made branching_sprites_clock
    python benchmarks/diag/fit_clock.py branching_sprites_colour --out /tmp/c.pt --episodes 4 --iterations 5   # a smoke run

The model's other weights and its filter settings are kept (unlike ``examples/pretrain.py
refit.checkpoint=...``, which also applies the yaml's test switches). Prints the fit's report.
"""
import json
from pathlib import Path

import torch

from common import add_model_arg, load_model, make_parser
from torchrl_swb.data import load_dataset
from torchrl_swb.refit import fit_appearance_clock, with_appearance_clock


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="branching_sprites_colour")
    p.add_argument("--out", required=True, help="where the model with its clock is written")
    p.add_argument("--data", default="data/nospawn2_train", help="recorded training episodes")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--iterations", type=int, default=4000)
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--window", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = with_appearance_clock(load_model(args.model), args.hidden_dim)
    data = load_dataset(args.data)
    report = fit_appearance_clock(model, torch.as_tensor(data["pixels"][: args.episodes]), iterations=args.iterations,
                                  window=args.window)
    print(json.dumps(report))
    print("wrote", model.save(Path(args.out)))


if __name__ == "__main__":
    main()
