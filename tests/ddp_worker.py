"""What one rank of the distributed-training tests runs (spawned processes import it by name)."""
import contextlib
import os

import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import TrainConfig, train

_REAL = {name: getattr(torch, name) for name in ("randn", "rand", "multinomial")}


def _randn(*size, generator=None, **kw):
    return _REAL["randn"](*size, generator=generator, **kw) if generator is not None else torch.zeros(*size, **kw)


def _rand(*size, generator=None, **kw):
    return _REAL["rand"](*size, generator=generator, **kw) if generator is not None else torch.full(
        size[0] if len(size) == 1 and not isinstance(size[0], int) else size, 0.5, **kw)


def _multinomial(probs, num_samples, replacement=False, *, generator=None, **kw):
    if generator is not None:
        return _REAL["multinomial"](probs, num_samples, replacement, generator=generator, **kw)
    return probs.argmax(-1, keepdim=True).expand(*probs.shape[:-1], num_samples).contiguous()


@contextlib.contextmanager
def noiseless():
    """The model's draws from torch's default generator made constants (Gaussian noise 0, uniforms
    0.5, a resampling draw the heaviest particle); draws from an explicit generator (the
    sampler's) stay random. The ELBO is then a deterministic function of the batch and the
    weights, so how the batch is split over ranks can change the result by float rounding only."""
    torch.randn, torch.rand, torch.multinomial = _randn, _rand, _multinomial
    try:
        yield
    finally:
        torch.randn, torch.rand, torch.multinomial = _REAL["randn"], _REAL["rand"], _REAL["multinomial"]


def train_tiny(data_path, settings: dict, *, noise: bool = False) -> dict:
    """Train a tiny model (seed 0) on the dataset at ``data_path``; its final state_dict."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny())
    dataset = load_dataset(data_path)
    with contextlib.nullcontext() if noise else noiseless():
        train(model, dataset, TrainConfig(**settings), progress=False)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def rank_main(rank: int, size: int, port: int, data_path: str, settings: dict, out_dir: str) -> None:
    """One rank: join a gloo group on localhost, train, write this rank's final weights."""
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=size)
    try:
        state = train_tiny(data_path, settings)
    finally:
        dist.destroy_process_group()
    torch.save(state, os.path.join(out_dir, f"rank{rank}.pt"))
