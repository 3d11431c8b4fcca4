"""Where a checkpoint's strongest encoder cells lie on a dataset's last episodes, and its SPACE reconstruction.

On frame 5 of the dataset's last 50 episodes: the share of visible objects with one of the six
strongest cells within 0.15, the share of those cells on an object, the mean number of cells of
presence > 0.5; writes frames over the curriculum's reconstruction (background included) as PNG.

    python benchmarks/diag/cells.py outputs/maze2/model.pt data/maze_train /tmp/cells.png
    python benchmarks/diag/cells.py maze data/maze_train /tmp/cells.png --episodes 2   # the shipped maze model
"""
import imageio
import numpy as np
import torch

from torchrl_swb.data import load_dataset

from common import add_model_arg, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="maze")
    p.add_argument("data", nargs="?", default="data/maze_train", help="a recorded dataset (default data/maze_train)")
    p.add_argument("out", nargs="?", default="cells.png", help="the PNG written (default cells.png)")
    p.add_argument("--episodes", type=int, default=50, help="the dataset's last episodes scored (default 50)")
    p.add_argument("--frame", type=int, default=5, help="the frame of each episode scored (default 5)")
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model); m.eval()
    ds = load_dataset(args.data)[-args.episodes:]
    x = ds["pixels"][:, args.frame].movedim(-1, -3).float() / 255.0
    gt, vis = ds["gt_position"][:, args.frame], ds["gt_visible"][:, args.frame]
    with torch.no_grad():
        cells = m.encoder(x); p = torch.sigmoid(cells.pres_logits)
        top = p.topk(6, -1).indices
        pos = cells.position.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
        d = (pos.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1).masked_fill(~vis.unsqueeze(1), 9)
        print(f"visible objects with a top-6 cell within .15: {(d.min(1).values < 0.15)[vis].float().mean():.2f}; "
              f"top-6 cells on objects: {(d.min(2).values < 0.15).float().mean():.2f}; "
              f"cells pres>.5: {(p > 0.5).sum(-1).float().mean():.1f}")
        r = m.space_loss(x[:6], generator=torch.Generator().manual_seed(0))
        rows = [torch.cat(list(t), -1) for t in (x[:6], r.reconstruction)]
        img = (torch.cat(rows, -2).clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        imageio.imwrite(args.out, np.kron(img, np.ones((2, 2, 1), np.uint8)))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
