"""Device-agnostic code, checked on the CPU: the work of a CUDA run creates every tensor where its
inputs are.

A tensor made by a factory (``torch.zeros``, ``arange``, ``rand``, ``tensor``, ...) without
``device=`` lands on the default device: on a CUDA run that is the CPU, and the next op that meets
a CUDA tensor fails (or, for a scalar, copies). :class:`NoDefaultDevice` records every such call
made from this project's code while the filter step, the ELBO and its backward, generation, the
transform's rollout, the imagination env and a planner run; there must be none. The generators
the project makes are on the model's device, and inputs on another device than the model's are
moved to it (checked with the CPU as both, the only device here).
"""
from __future__ import annotations

import traceback
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torchrl.envs import TransformedEnv

from torchrl_swb import SWBConfig, SWBWorldModel
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.imagination import ImaginationEnv
from torchrl_swb.planner import BeliefSimulator, MCTSPlanner, RandomShootingPlanner
from torchrl_swb.reward import RewardHead
from torchrl_swb.transform import SWBTransform

from test_model import sprite_frames

PACKAGE = str(Path(__file__).resolve().parents[1] / "torchrl_swb")
FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.rand, torch.randn, torch.randint,
             torch.randperm, torch.eye, torch.tensor, torch.linspace, torch.as_tensor}


#: the planners' tree search runs on the host: its actions, returns and visit counts are CPU
#: tensors by design (the imagination env moves the actions to the belief's device, and the
#: belief simulator hands the rewards back to the host)
HOST_SIDE = "planner.py"


class NoDefaultDevice(TorchFunctionMode):
    """Records ``(file, line, factory)`` of factory calls from the package (its own lines, not
    the libraries it calls) without ``device=``.

    ``torch.tensor`` / ``as_tensor`` of a tensor keep its device and are not recorded; nor are
    the ``*_like`` and ``new_*`` forms (they take their input's device)."""

    def __init__(self):
        super().__init__()
        self.calls: set[tuple[str, int, str]] = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None:
            if not (func in (torch.tensor, torch.as_tensor) and args and isinstance(args[0], torch.Tensor)):
                caller = traceback.extract_stack()[-2]  # the code that called the factory
                if caller.filename.startswith(PACKAGE) and not caller.filename.endswith(HOST_SIDE):
                    self.calls.add((caller.filename[len(PACKAGE) + 1:], caller.lineno, func.__name__))
        return func(*args, **kwargs)


def test_the_mode_sees_a_factory_without_device():
    from torchrl_swb.nn import renderer

    with NoDefaultDevice() as mode:
        torch.zeros(2, device="cpu")  # with a device: fine
        renderer.math.prod([2])  # not a factory
    assert mode.calls == set()
    with NoDefaultDevice() as mode:
        exec(compile("import torch\ntorch.arange(3)\n", f"{PACKAGE}/fake.py", "exec"), {})
    assert mode.calls == {("fake.py", 2, "arange")}


@pytest.mark.parametrize("signal", ["vimco", "flip"])
def test_filter_elbo_and_generation_make_every_tensor_on_their_inputs_device(signal):
    model = SWBWorldModel(SWBConfig.tiny(visibility_signal=signal, background=True))
    px = sprite_frames(4)
    g = torch.Generator(device="cpu").manual_seed(0)
    with NoDefaultDevice() as mode:
        model.eval()
        belief = model.init_belief([2])
        for t in range(3):
            belief, _ = model.filter_step(belief, px[:, t], generator=g, render=t == 2)
        model.generate(belief, 2, generator=g, render=True)
        model.train()
        model.elbo(px[:, :3], num_particles=2, generator=g).loss.backward()
        model.space_loss(px[:, 0].movedim(-1, -3).float() / 255).loss.backward()
    assert mode.calls == set(), sorted(mode.calls)


def test_transform_imagination_env_and_planners_make_every_tensor_on_the_models_device():
    model = SWBWorldModel(SWBConfig.tiny(num_actions=5)).eval()
    head = RewardHead.for_model(model, 5)
    with NoDefaultDevice() as mode:
        transform = SWBTransform(model, num_particles=2, seed=0, device="cpu")
        assert transform.generator.device == next(model.parameters()).device
        env = TransformedEnv(make_torchrl_env("swb/Maze-v0", image_size=32, max_steps=6), transform)
        try:
            imagine = ImaginationEnv(model, head, num_actions=5, num_particles=2, seed=0)
            for planner in (RandomShootingPlanner(BeliefSimulator(imagine), num_actions=5, num_futures=6, depth=2),
                            MCTSPlanner(BeliefSimulator(imagine), num_actions=5, num_futures=6, depth=2)):
                td = env.rollout(3, planner)
                assert td["belief"].batch_size == (3, 2)
        finally:
            env.close()
    assert mode.calls == set(), sorted(mode.calls)


def test_inputs_are_moved_to_the_models_device():
    """Pixels and actions are copied to the model's device; here both are the CPU, so the check is
    that the path runs and changes nothing (a CUDA run was not available to this project)."""
    model = SWBWorldModel(SWBConfig.tiny()).eval()
    px = sprite_frames(2)
    b1, o1 = model.filter_step(model.init_belief([2]), px[:, 0], generator=torch.Generator().manual_seed(0))
    b2, o2 = model.filter_step(model.init_belief([2]), px[:, 0].to("cpu"),
                               generator=torch.Generator(device="cpu").manual_seed(0))
    assert (b1 == b2).all()
    assert b1["files", "position"].device == next(model.parameters()).device


def test_training_device_is_checked_early():
    import importlib.util

    spec = importlib.util.spec_from_file_location("pretrain_example", Path(__file__).resolve().parents[1] / "examples"
                                                  / "pretrain.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.training_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="device must be a torch device"):
        mod.training_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            mod.training_device("cuda")
