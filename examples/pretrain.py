"""Pretrain the SWB world model (AESMC ELBO after a SPACE curriculum) on a recorded dataset.

Installed (``pip install torchrl_swb``), the same job is the console script ``swb-pretrain``
(``swb-pretrain --help`` lists its options); ``python -m torchrl_swb.examples.pretrain`` too.

    python examples/pretrain.py                                   # the embedded default
    python examples/pretrain.py resume=true                       # continue a killed run
    python examples/pretrain.py train.iterations=20 data.num_episodes=4 out=/tmp/p   # smoke run
    python examples/pretrain.py model.kind=aesmc out=outputs/aesmc   # the AESMC baseline, same data
    python examples/pretrain.py refit.checkpoint=checkpoints/branching_sprites.pt out=/tmp/r   # refit only

``model.kind=aesmc`` trains :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` with a capacity
matched to the preset's SWB (``AESMCConfig.matched_to``; SWB's overrides set only the SWB sizes
it is matched to), the same ELBO loop without the SPACE curriculum, then fits its position probe
on ``probe.episodes`` training episodes (frozen model) and writes OUT/model_probe.pt.

``test_overrides`` is the trained model's :class:`~torchrl_swb.config.FilterConfig` (the filter's
inference settings: the proposal, the imagination, lineage, geometry; checked when the job starts):
the progress evaluations filter with it and model.pt ships with it; training itself runs the
paper's filter. After training, ``refit.iterations`` > 0 refits the prior head on the visible transitions of
``refit.episodes`` training episodes (:func:`torchrl_swb.refit.refit_prior`; the rest frozen) and
writes OUT/refit.json; ``refit.checkpoint`` does that to a trained model without training.

Under ``torchrun`` the same command trains on P processes (``torchrun --nproc_per_node=P
examples/pretrain.py ...``, multi-node with torchrun's usual ``--nnodes`` / ``--rdzv-*`` flags):
DistributedDataParallel with gradients averaged over the ranks, ``train.batch_size`` and
``train.space_batch`` per rank (the global batch P times larger; :mod:`torchrl_swb.train`), the
noise seeded per rank, backend gloo on CPU and nccl on CUDA. Rank 0 alone records a missing
dataset, logs, evaluates and writes every file; ``resume=true`` continues on any number of ranks.

Two runs with the same settings give the same model: ``train.seed`` seeds torch before the model
is built (and the training loop again, with the sampler). ``resume=true`` continues OUT/train_state.pt
with the same settings only: a changed model or ``train.*`` field is refused when the job starts,
naming each (only ``train.iterations``, ``train.max_minutes``, ``train.checkpoint_every_s`` and
``train.log_every`` may change; :data:`torchrl_swb.train.RESUMABLE_FIELDS`), and the rows the
killed run logged after its last checkpoint are dropped from the CSV logs before they come again.

Writes OUT/model.pt (the world model, `SWBWorldModel.load`), OUT/train_state.pt (resumable),
OUT/history.json (the training curve), OUT/eval.json (held-out tracking figures) and the
logger's files under OUT/logs (a fresh run into a used OUT renames the old OUT/logs/pretrain to
pretrain.old1, .old2, ...; ``resume=true`` appends to it). At every held-out evaluation the
logger also gets the belief picture of held-out episode 0 (``eval.pictures``; an animation and a
strip: TensorBoard's Images tab, W&B media, or for ``logger=csv`` the files
OUT/logs/pretrain/videos/heldout/belief_IT.gif and belief_strip_IT.png, mp4 / pt by the CSV
logger's video format when it can write them; the end-of-run one as videos/final/).
"""
import json
import os
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.data import load_dataset, previous_actions, record_dataset
from torchrl_swb.evaluate import fit_figures, heldout_episodes, tracking_figures
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.refit import refit_prior
from torchrl_swb.train import (TrainConfig, check_resume, init_distributed, load_training_state, set_aside_logs,
                               train)
from torchrl_swb.viz import log_belief


def make_logger(kind: str, out: Path, resume: bool = False):
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    if not resume:  # a fresh run into a used OUT: keep the old logs beside, do not append to them
        old = set_aside_logs(out / "logs", "pretrain")
        if old is not None:
            print(f"the previous logs of {out} are kept in {old}")
    return get_logger(kind, logger_name=str(out / "logs"), experiment_name="pretrain")


FIGURES = ("visible_position_error", "reattachment_rate", "false_files_per_step", "imagination_hit_rate")
FIT_FIGURES = ("elbo_per_frame", "reconstruction_mse")  # an env without ground truth


def external_kwargs(cfg: DictConfig) -> dict:
    """``data.external`` (the options of an env that is not the package's: pixels, crop, flicker,
    wrappers, ground_truth, make_kwargs; torchrl_swb.external.make_pixel_gym) as plain containers."""
    ext = cfg.data.get("external")
    return OmegaConf.to_container(ext, resolve=True) if ext else {}


def data_env_id(cfg: DictConfig):
    env_id = cfg.data.env_id
    return OmegaConf.to_container(env_id, resolve=True) if OmegaConf.is_config(env_id) else env_id


def make_heldout(cfg: DictConfig, num_episodes: int, image_size: int):
    """Held-out episodes of the data's env (reset seeds 10000+), ground truth when it has one."""
    probs = cfg.data.get("action_probs")
    return heldout_episodes(data_env_id(cfg), num_episodes=num_episodes, steps=cfg.eval.steps,
                            min_steps=cfg.eval.get("min_steps"), image_size=image_size,
                            action_probs=None if probs is None else list(probs), **external_kwargs(cfg))


def heldout_figures(model, episodes, num_particles: int = 10) -> tuple[dict, tuple]:
    """The quick tracking figures with ground truth, else the fit figures; and the names to print."""
    if "gt_position" in episodes.keys():
        return tracking_figures(model, episodes, num_particles=num_particles), FIGURES
    return fit_figures(model, episodes, num_particles=num_particles), FIT_FIGURES


def heldout_progress(model, cfg: DictConfig, out: Path, logger, space_iterations: int):
    """An ``on_log`` callback: every ``eval.every_minutes`` of training wall clock (after the
    curriculum), the quick tracking figures (with the model's filter_config, ``test_overrides``; before the refit) on
    ``eval.progress_episodes`` held-out episodes (K = 10)
    go into the log row (``row["heldout"]``, so history.json carries the time-to-quality curve),
    the logger (``heldout/NAME``) and a snapshot ``OUT/model_latest.pt``; with ``eval.pictures``
    the belief picture of the first of those episodes (K = 10, filtered as the figures) goes to the
    logger too, as ``heldout/belief`` (every step) and ``heldout/belief_strip`` (every 5th step),
    at the iteration (:func:`torchrl_swb.viz.log_belief`)."""
    every = cfg.eval.get("every_minutes")
    if not every or cfg.eval.get("progress_episodes", 0) <= 0:
        return None
    episodes = make_heldout(cfg, cfg.eval.progress_episodes, model.config.image_size)
    last = {"wall": None}
    pictures = logger is not None and cfg.eval.get("pictures", True)

    def on_log(row: dict) -> None:
        if row["iteration"] <= space_iterations:
            return
        if last["wall"] is not None and row["wall_s"] - last["wall"] < 60 * every:
            return
        last["wall"] = row["wall_s"]
        t0 = time.time()
        try:
            figures, names = heldout_figures(model, episodes)  # with model.filter_config = test_overrides
        except ValueError as err:  # e.g. the filter's weights went NaN: say so, keep training (the run is checkpointed)
            row["heldout"] = {"error": str(err)}
            print(f"[it {row['iteration']}] held-out evaluation failed, training goes on: {err}", flush=True)
            return
        if pictures:
            log_belief(logger, model, episodes[0], step=row["iteration"], num_particles=10, name="heldout/belief")
        row["heldout"] = {k: float(figures[k]) for k in names}  # plain floats: train_state.pt holds the rows
        row["heldout"]["eval_s"] = time.time() - t0
        if logger is not None:
            for k in names:
                logger.log_scalar(f"heldout/{k}", figures[k], step=row["iteration"])
        model.save(out / "model_latest.pt")
        print(f"[it {row['iteration']}, {row['wall_s'] / 60:.1f} min] held-out: "
              + ", ".join(f"{k} {figures[k]:.3f}" for k in names), flush=True)

    return on_log


def fit_aesmc_probe(model, dataset, cfg: DictConfig, out: Path) -> None:
    """Fit AESMC's position probe on training episodes (frozen model), save it, and print the
    held-out position log-likelihood (K = 10) through it."""
    from torchrl_swb.baselines.aesmc import fit_probe, save_probe
    from torchrl_swb.evaluate import belief_metrics

    E = min(cfg.probe.episodes, dataset.shape[0])
    part = dataset[:E]
    actions = None
    if model.config.num_actions > 0:  # the dataset holds at step t the action taken after x_t; the model reads a_{t-1}
        actions = previous_actions(part["action"])
    t0 = time.time()
    fit = fit_probe(model, part["pixels"], part["gt_position"], part["gt_visible"], gt_present=part["gt_present"],
                    actions=actions,
                    iterations=cfg.probe.iterations, lr=cfg.probe.lr, num_particles=10,
                    batch_size=cfg.probe.batch_size, generator=torch.Generator().manual_seed(0))
    path = save_probe(fit.probe, out / "model_probe.pt")
    print(f"probe fitted on {E} episodes in {time.time() - t0:.0f} s (final loss {float(fit.loss[-1]):.4f}); wrote {path}")
    if cfg.eval.episodes > 0:
        episodes = make_heldout(cfg, cfg.eval.episodes, model.config.image_size)
        if "gt_position" not in episodes.keys():
            print("held-out: the env has no ground truth (data.external.ground_truth): no position figures")
            return
        m = belief_metrics(model, episodes, num_particles=10, files_of=fit.probe.as_files)
        figures = {k: m[k] for k in ("position_log_lik", "position_log_lik_visible", "position_log_lik_invisible")}
        (out / "eval.json").write_text(json.dumps(figures, indent=2, default=float))
        print("held-out: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items()))


def fit_clock(model, dataset, clock: DictConfig, seed: int, out: Path, *, progress: bool):
    """Give ``model`` an appearance clock of ``clock.hidden_dim`` (its other weights kept), fit it on
    the `what` sequences of ``clock.episodes`` training episodes, save ``out/model.pt``, report."""
    from torchrl_swb.refit import fit_appearance_clock, with_appearance_clock

    t1 = time.time()
    E = min(int(clock.episodes), dataset.batch_size[0])
    actions = previous_actions(dataset["action"][:E]) if model.config.num_actions > 0 else None
    model = with_appearance_clock(model, int(clock.hidden_dim))
    report = fit_appearance_clock(model, dataset["pixels"][:E], actions, iterations=int(clock.iterations),
                                  window=int(clock.window), seed=seed, progress=progress)
    report["seconds"] = round(time.time() - t1, 1)
    model.save(out / "model.pt")
    (out / "clock.json").write_text(json.dumps(report, indent=2))
    print(f"appearance clock fitted on {report['windows']} file lives of {E} episodes in {report['seconds']:.0f} s: "
          f"held-out nll {report['before']:.3f} -> {report['after']:.3f} nats per value; wrote {out / 'model.pt'}")
    return model


def fit_motion(model, dataset, motion: DictConfig, seed: int, out: Path, *, progress: bool):
    """Give ``model`` a branch motion prior (``motion.branches`` × ``motion.hidden_dim``; its other
    weights kept), fit it on the positions of ``motion.episodes`` training episodes, switch the
    hand-set imagination off in its filter settings (the prior imagines hidden files), save
    ``out/model.pt``, report."""
    import dataclasses

    from torchrl_swb.refit import fit_branch_motion, with_branch_motion

    t1 = time.time()
    E = min(int(motion.episodes), dataset.batch_size[0])
    actions = previous_actions(dataset["action"][:E]) if model.config.num_actions > 0 else None
    model = with_branch_motion(model, int(motion.branches), int(motion.hidden_dim), kind=str(motion.get("kind", "phase")),
                               context=int(motion.get("context", 0)), context_size=float(motion.get("context_size", 0.5)),
                               what=bool(motion.get("what", False)))
    model.filter_config = dataclasses.replace(model.filter_config, imagination_velocity_std=(0.0, 0.0),
                                              velocity_smoothing=0.0)
    report = fit_branch_motion(model, dataset["pixels"][:E], actions, iterations=int(motion.iterations),
                               window=int(motion.window), bridge=int(motion.bridge), outlier=float(motion.outlier),
                               seed=seed, progress=progress)
    report["seconds"] = round(time.time() - t1, 1)
    model.save(out / "model.pt")
    (out / "motion.json").write_text(json.dumps(report, indent=2))
    print(f"branch motion fitted on {report['windows']} visible stretches of {E} episodes in {report['seconds']:.0f} s: "
          f"held-out nll {report['before']:.3f} -> {report['after']:.3f} nats per coordinate; hand-set imagination "
          f"off; wrote {out / 'model.pt'}")
    return model


def with_test_overrides(filter_config: FilterConfig, test_overrides: dict) -> FilterConfig:
    """``filter_config`` with the yaml's ``test_overrides`` (FilterConfig fields); a field that is
    not one (an architecture field, a typo, a removed switch) is refused naming ``test_overrides``."""
    try:
        return FilterConfig.from_dict({**filter_config.to_dict(), **test_overrides})
    except ValueError as err:
        raise ValueError(f"test_overrides: {err} (architecture fields go in model.overrides)") from None


@hydra.main(config_path=".", config_name="pretrain", version_base="1.3")
def main(cfg: DictConfig) -> None:
    device = training_device(cfg.get("device", "cpu"))
    rank, size = init_distributed(device)  # torchrun: join its process group (gloo on the CPU, nccl on CUDA)
    try:
        run(cfg, rank, size)
    finally:
        if size > 1:
            torch.distributed.destroy_process_group()


def training_device(name: str) -> torch.device:
    """``device`` of the config as a torch device; a plain ``cuda`` under torchrun is this rank's GPU."""
    try:
        device = torch.device(str(name))
    except RuntimeError:
        raise ValueError(f"device must be a torch device such as cpu, cuda or cuda:1, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r} but this machine has no CUDA device (torch {torch.__version__})")
        if device.index is None and "LOCAL_RANK" in os.environ:
            device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def run(cfg: DictConfig, rank: int = 0, size: int = 1) -> None:
    lead = rank == 0
    torch.set_num_threads(cfg.threads)
    # Denormal floats (a fresh AESMC decoder's gradients) make CPU convolution backward ~3x slower; flush them
    torch.set_flush_denormal(True)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.train.seed)  # the model's initial weights: the same settings, the same model
    # --- model --------------------------------------------------------------------------------
    config = getattr(SWBConfig, cfg.model.preset)(**OmegaConf.to_container(cfg.model.overrides))
    kind = cfg.model.get("kind", "swb")
    if kind == "swb":
        model = SWBWorldModel(config)
    elif kind == "aesmc":
        from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel

        model = AESMCWorldModel(AESMCConfig.matched_to(config))
    else:
        raise ValueError(f"model.kind must be 'swb' or 'aesmc', got {kind!r}")
    if cfg.model.get("init"):  # fine-tuning: the weights of a model file, the config of this run
        if kind != "swb":
            raise ValueError("model.init needs model.kind=swb")
        start = SWBWorldModel.load(cfg.model.init)
        state, fresh = start.state_dict(), model.state_dict()
        # a single-Gaussian model warm-starts a mixture prior: its new entries keep their start
        # (near the single Gaussian by construction, PriorHead.start_mixture)
        added = sorted(k for k in fresh if k not in state and k.startswith("prior.mixture."))
        if added and start.config.prior_velocity_components == 1 < config.prior_velocity_components:
            state = {**state, **{k: fresh[k] for k in added}}
            print(f"model.init: {len(added)} entries of the mixture prior start fresh ({', '.join(added)})")
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise ValueError(f"model.init={cfg.model.init!r} does not fit model.preset={cfg.model.preset!r} with "
                             f"these overrides (another architecture): {err}") from None
        print(f"model.init: started from the weights of {cfg.model.init}")
    model.to(training_device(cfg.get("device", "cpu")))  # the batches follow the model (filter_step, elbo, space_loss)
    test_overrides = OmegaConf.to_container(cfg.test_overrides) if cfg.get("test_overrides") else {}
    if kind == "swb":
        with_test_overrides(model.filter_config, test_overrides)  # refused now, not after training
    tcfg = TrainConfig(**OmegaConf.to_container(cfg.train))
    if kind == "aesmc" and tcfg.space_iterations:
        print(f"model.kind=aesmc: no SPACE curriculum (train.space_iterations {tcfg.space_iterations} -> 0)")
        tcfg = TrainConfig(**{**OmegaConf.to_container(cfg.train), "space_iterations": 0})
    refit = cfg.get("refit", {})
    for stage in ("clock", "motion"):
        if cfg.get(stage, {}).get("iterations", 0) > 0 and kind != "swb":
            raise ValueError(f"{stage}.iterations > 0 needs model.kind=swb (its sequences come from the SWB filter's "
                             f"one-particle runs, collect_file_runs)")
    motion_cfg = cfg.get("motion", {})
    if motion_cfg.get("iterations", 0) > 0:  # refused now, not after training
        if motion_cfg.get("kind", "phase") not in ("phase", "step"):
            raise ValueError(f"motion.kind must be 'phase' or 'step', got {motion_cfg.get('kind')!r}")
        if motion_cfg.get("context", 0) and not (config.background and motion_cfg.get("kind") == "step"):
            raise ValueError("motion.context > 0 needs motion.kind=step and a model with the background module")
        if motion_cfg.get("what", False) and motion_cfg.get("kind") != "step":
            raise ValueError("motion.what=true needs motion.kind=step")
    if cfg.resume and not refit.get("checkpoint"):  # other settings than the run's: refused now, before any work
        state_path = out / "train_state.pt"
        if not state_path.exists():
            raise FileNotFoundError(f"resume=true but there is no training state at {str(state_path)!r}")
        check_resume(load_training_state(state_path), tcfg, model, state_path)
    # --- data ---------------------------------------------------------------------------------
    path = Path(cfg.data.path)
    if lead and not path.exists():  # rank 0 records it (the folder appears complete, by a rename)
        if size > 1:
            print(f"rank 0 of {size} records {path}; the other ranks wait")
        probs = cfg.data.get("action_probs")
        record_dataset(data_env_id(cfg), path, num_episodes=cfg.data.num_episodes, max_steps=cfg.data.max_steps,
                       num_envs=cfg.data.num_envs, seed=cfg.data.seed,
                       env_kwargs={"image_size": config.image_size, **external_kwargs(cfg)},
                       action_probs=None if probs is None else list(probs), progress=cfg.progress)
    if size > 1:  # the other ranks wait for it
        torch.distributed.barrier()
    dataset = load_dataset(path)
    if dataset["pixels"].shape[-2] != config.image_size:
        raise ValueError(f"data.path holds {dataset['pixels'].shape[-2]}-pixel frames but the model expects "
                         f"{config.image_size}: record a dataset at that size or choose another preset")
    # --- train --------------------------------------------------------------------------------
    logger = make_logger(cfg.logger, out, resume=bool(cfg.resume)) if lead else None
    t0 = time.time()
    if kind == "swb":  # the filter the trained model ships with (training itself runs the paper's)
        model.filter_config = with_test_overrides(model.filter_config, test_overrides)
    on_log = heldout_progress(model, cfg, out, logger, tcfg.space_iterations) if kind == "swb" and lead else None
    if refit.get("checkpoint"):  # refit a trained model's prior alone: no training
        if kind != "swb":
            raise ValueError("refit.checkpoint needs model.kind=swb (the refit fits SWB's prior head)")
        if not lead:  # the refit is one process's work
            return
        model = SWBWorldModel.load(refit.checkpoint)
        history = []
    else:
        history = train(model, dataset, tcfg, state_path=out / "train_state.pt", resume=cfg.resume,
                        logger=logger, progress=cfg.progress, on_log=on_log)
        if not lead:  # every rank holds the same weights: rank 0 writes, refits and evaluates alone
            return
        if size > 1:
            print(f"trained on {size} ranks: global batch {size} x {tcfg.batch_size} sequences "
                  f"({size} x {tcfg.space_batch} curriculum frames)")
        model.save(out / "model.pt")
        (out / "history.json").write_text(json.dumps(history))
        print(f"trained {history[-1]['iteration'] if history else 0} iterations in {time.time() - t0:.0f} s; "
              f"wrote {out / 'model.pt'}")
    if kind == "swb" and test_overrides:  # the filter settings of the trained model (kept in model.pt)
        model.filter_config = with_test_overrides(model.filter_config, test_overrides)
        model.save(out / "model.pt")
        print("test_overrides: " + ", ".join(f"{k}={v}" for k, v in test_overrides.items()))
    if kind == "swb" and refit.get("iterations", 0) > 0:
        t1 = time.time()
        E = min(int(refit.episodes), dataset.batch_size[0])
        # the filter reads a_{t-1} with x_t; the dataset stores a_t at step t (before 2026-12-18 the refit
        # passed a_t here, one step early: docs/experiments/planning.md)
        actions = previous_actions(dataset["action"][:E]) if model.config.num_actions > 0 else None
        report = refit_prior(model, dataset["pixels"][:E], actions, iterations=int(refit.iterations),
                             num_particles=int(refit.num_particles), seed=tcfg.seed, progress=cfg.progress)
        report["seconds"] = time.time() - t1
        model.save(out / "model.pt")
        (out / "refit.json").write_text(json.dumps(report, indent=2))
        print(f"refit the prior on {report['transitions']} visible transitions of {E} episodes in "
              f"{report['seconds']:.0f} s: held-out nll {report['before']:.2f} -> {report['after']:.2f} nats; "
              f"wrote {out / 'model.pt'}")
    clock = cfg.get("clock", {})
    if kind == "swb" and clock.get("iterations", 0) > 0:
        model = fit_clock(model, dataset, clock, tcfg.seed, out, progress=cfg.progress)
    motion = cfg.get("motion", {})
    if kind == "swb" and motion.get("iterations", 0) > 0:
        model = fit_motion(model, dataset, motion, tcfg.seed, out, progress=cfg.progress)
    if kind == "aesmc":
        fit_aesmc_probe(model, dataset, cfg, out)
        return
    # --- held-out tracking figures --------------------------------------------------------------
    if cfg.eval.episodes > 0:
        episodes = make_heldout(cfg, cfg.eval.episodes, config.image_size)
        figures, names = heldout_figures(model, episodes)
        (out / "eval.json").write_text(json.dumps(figures, indent=2, default=float))
        print("held-out: " + ", ".join(f"{k} {figures[k]:.3f}" for k in names))
        if logger is not None and cfg.eval.get("pictures", True):  # the finished model's belief, after the refit
            step = history[-1]["iteration"] if history else 0
            log_belief(logger, model, episodes[0], step=step, num_particles=10, name="final/belief")


if __name__ == "__main__":
    main()
