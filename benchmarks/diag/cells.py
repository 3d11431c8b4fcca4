"""Where a checkpoint's strongest encoder cells lie on held-out frames, and its SPACE reconstruction.

    python benchmarks/diag/cells.py outputs/maze2/model.pt data/maze_train /tmp/cells.png

On frame 5 of the dataset's last 50 episodes: the share of visible objects with one of the six
strongest cells within 0.15, the share of those cells on an object, the mean number of cells of
presence > 0.5; writes frames over the curriculum's reconstruction (background included) as PNG.
"""
import sys, torch, numpy as np, imageio
torch.set_num_threads(1)
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.data import load_dataset
ckpt, data, out = sys.argv[1], sys.argv[2], sys.argv[3]
m = SWBWorldModel.load(ckpt); m.eval(); cfg = m.config
ds = load_dataset(data)[-50:]
x = ds["pixels"][:, 5].movedim(-1, -3).float() / 255.0
gt, vis = ds["gt_position"][:, 5], ds["gt_visible"][:, 5]
with torch.no_grad():
    cells = m.encoder(x); p = torch.sigmoid(cells.pres_logits)
    top = p.topk(6, -1).indices
    pos = cells.position.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
    d = (pos.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1).masked_fill(~vis.unsqueeze(1), 9)
    print(f"visible objects with a top-6 cell within .15: {(d.min(1).values < 0.15)[vis].float().mean():.2f}; "
          f"top-6 cells on objects: {(d.min(2).values < 0.15).float().mean():.2f}; cells pres>.5: {(p > 0.5).sum(-1).float().mean():.1f}")
    r = m.space_loss(x[:6], generator=torch.Generator().manual_seed(0))
    rows = [torch.cat(list(t), -1) for t in (x[:6], r.reconstruction)]
    img = (torch.cat(rows, -2).clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    imageio.imwrite(out, np.kron(img, np.ones((2, 2, 1), np.uint8)))
