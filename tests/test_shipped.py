"""The shipped checkpoints load and track what they see on fresh held-out episodes.

Figures measured on 50 episodes (docs/experiments/pretraining_sprites.md): visible position error 0.038 (sprites) and
0.027 (maze) at K = 10. Here 3 episodes of 20 steps at K = 4 must stay under 0.1, the error of a
file one sprite-width off; a model that lost its objects scores 0.3 (the cap). The Food Chase model
(0.104 on 4 episodes of ``examples/track.py``) finds three of its four objects, never the food, so it
must stay under 0.2, below a model that lost them all.
"""
import pytest
import torch

from torchrl_swb.evaluate import heldout_episodes, tracking_figures
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import StepMotion


@pytest.mark.parametrize("name, env_id, bound", [("branching_sprites", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("branching_sprites_colour", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("branching_sprites_clock", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("branching_sprites_clock_motion", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("branching_sprites_motion", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("maze", "swb/Maze-v0", 0.1),
                                                 ("foodchase", "swb/FoodChase3D-v0", 0.2)])
def test_shipped_model_tracks_visible_objects(name, env_id, bound):
    torch.manual_seed(0)
    model = SWBWorldModel.from_pretrained(name).eval()
    episodes = heldout_episodes(env_id, num_episodes=3, steps=20, image_size=model.config.image_size)
    figures = tracking_figures(model, episodes, num_particles=4, seed=0)
    assert figures["visible_position_error"] < bound, figures
    assert figures["false_files_per_step"] < 0.3, figures


# visible colour match on 30 held-out episodes of 50 steps, K = 10 (benchmarks/appearance.py,
# docs/experiments/appearance.md): branching_sprites_colour 0.927, maze 0.971, Food Chase 0.686 (chance
# 0.21 / 0.51 / 0.26). Here 3 episodes of 20 steps at K = 4 (measured 0.931, 0.919 and 0.692; chance
# 0.35 / 0.35 / 0.25) must stay above a bound between chance and the measured figure. The grey
# branching_sprites (0.119) has no colour test.
@pytest.mark.parametrize("world, name, env_id, bound", [("sprites", "branching_sprites_colour",
                                                         "swb/BranchingSprites-NoSpawn2-v0", 0.8),
                                                        ("maze", "maze", "swb/Maze-v0", 0.8),
                                                        ("foodchase", "foodchase", "swb/FoodChase3D-v0", 0.45)])
def test_shipped_model_draws_its_objects_colours(world, name, env_id, bound):
    import importlib

    import numpy as np

    from torchrl_swb.appearance import colour_figures

    module = {"sprites": "torchrl_swb.envs.branching_sprites", "maze": "torchrl_swb.envs.maze",
              "foodchase": "torchrl_swb.envs.foodchase3d"}[world]
    palette = np.asarray(importlib.import_module(module).PALETTE)
    torch.manual_seed(0)
    model = SWBWorldModel.from_pretrained(name).eval()
    episodes = heldout_episodes(env_id, num_episodes=3, steps=20, image_size=model.config.image_size)
    figures = colour_figures(model, episodes, palette, num_particles=4, seed=0)
    assert figures["num_visible_object_steps"] > 50
    assert figures["visible_colour_match"] > bound, figures


# hidden colour match (the sprite's *current* colour; it alternates every 5 steps while hidden) on 30
# held-out episodes, K = 10 (benchmarks/appearance.py, docs/experiments/appearance.md):
# branching_sprites_clock 0.719, branching_sprites_colour (the same model without the clock) 0.318,
# remembering the last colour seen 0.460. Here 4 episodes of 40 steps at K = 4 (115 hidden
# object-steps; measured 0.609 against 0.310, last-seen 0.487): the clock must stay above 0.45 and
# 0.15 above the model without it (about 3 binomial standard errors below the measured gap).
def test_shipped_clock_model_imagines_the_current_colour_of_hidden_sprites():
    import numpy as np

    from torchrl_swb.appearance import colour_figures
    from torchrl_swb.envs.branching_sprites import PALETTE

    episodes = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=4, steps=40)
    hidden = {}
    for name in ("branching_sprites_colour", "branching_sprites_clock"):
        torch.manual_seed(0)
        model = SWBWorldModel.from_pretrained(name).eval()
        figures = colour_figures(model, episodes, np.asarray(PALETTE), num_particles=4, seed=0)
        assert figures["num_hidden_object_steps"] > 80
        hidden[name] = figures["hidden_colour_match"]
    assert hidden["branching_sprites_clock"] > 0.45, hidden
    assert hidden["branching_sprites_clock"] > hidden["branching_sprites_colour"] + 0.15, hidden


# imagination hit rate (a hidden sprite has a file of some particle within 0.15) on 50 held-out
# episodes (benchmarks/tracking_quick.py, docs/experiments/imagination.md), with no hand-set imagination
# switch: branching_sprites_motion 0.835 at K = 10 and 0.251 at K = 1, branching_sprites_clock_motion
# 0.829 / 0.329; their weights without the branch motion prior (branching_sprites / _clock, switches
# off) 0.34-0.39 on validation episodes. Here 6 episodes of 50 steps (212 hidden object-steps) at K = 4
# (measured: motion 0.708 / clock_motion 0.618; K = 1 0.184 / 0.292; without the prior 0.184 / 0.212):
# the prior must stay above 0.45, 0.25 above the file prior alone (about 5 binomial standard errors
# below the smaller measured gap) and 0.15 above K = 1.
@pytest.mark.parametrize("name, base", [("branching_sprites_motion", "branching_sprites"),
                                        ("branching_sprites_clock_motion", "branching_sprites_clock")])
def test_shipped_motion_model_imagines_hidden_sprites_without_the_hand_set_walk(name, base):
    import dataclasses

    episodes = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=6, steps=50)
    fc = SWBWorldModel.from_pretrained(name).filter_config
    assert fc.imagination_velocity_std == (0.0, 0.0) and fc.velocity_smoothing == 0.0
    rate = {}
    for label, file, K in (("motion", name, 4), ("motion K=1", name, 1), ("file prior", base, 4)):
        torch.manual_seed(0)
        m = SWBWorldModel.from_pretrained(file).eval()
        m.filter_config = dataclasses.replace(m.filter_config, imagination_velocity_std=(0.0, 0.0), velocity_smoothing=0.0)
        rate[label] = tracking_figures(m, episodes, num_particles=K, seed=0)["imagination_hit_rate"]
    assert rate["motion"] > 0.45, rate
    assert rate["motion"] > rate["file prior"] + 0.25, rate
    assert rate["motion"] > rate["motion K=1"] + 0.15, rate


# The maze's step motion prior (docs/experiments/imagination.md): held-out imagination (100-step
# episodes, K = 10) 0.353 against the shipped maze file's 0.083. Here 6 episodes of 100 steps (633
# hidden object-steps) at K = 10 (measured: motion 0.272, K = 1 0.104, the maze file alone 0.093):
# the prior must beat the file prior by 0.1 and K = 1 by 0.08 (each about 3.5 standard errors of the
# difference below the measured gap).
def test_shipped_maze_motion_model_imagines_hidden_enemies_along_the_corridors():
    episodes = heldout_episodes("swb/Maze-v0", num_episodes=6, steps=100)
    rate = {}
    for label, file, K in (("motion", "maze_motion", 10), ("motion K=1", "maze_motion", 1), ("file prior", "maze", 10)):
        torch.manual_seed(0)
        m = SWBWorldModel.from_pretrained(file).eval()
        rate[label] = tracking_figures(m, episodes, num_particles=K, seed=0)["imagination_hit_rate"]
    assert isinstance(SWBWorldModel.from_pretrained("maze_motion").branch_motion, StepMotion)
    assert rate["motion"] > rate["file prior"] + 0.1, rate
    assert rate["motion"] > rate["motion K=1"] + 0.08, rate


# The AESMC baselines beside the SWB models (same data and training budget as theirs; the planning
# and reasoning tables compare against them). Held-out ELBO per step on 2 episodes of 10 steps,
# K = 4: the shipped file must beat an untrained model of its config by more than `margin` nats (measured
# gaps: sprites 675,647, maze 159,177, Food Chase 202,193; 15,651 / -5,780 / 14,916 against -659,995 /
# -164,956 / -187,277), and its position probe reads out every object of its world.
@pytest.mark.parametrize("name, env_id, objects, margin", [
    ("aesmc_sprites", "swb/BranchingSprites-NoSpawn2-v0", 2, 300_000.0),
    ("aesmc_maze", "swb/Maze-v0", 3, 80_000.0),
    ("aesmc_foodchase", "swb/FoodChase3D-v0", 4, 100_000.0),
])
def test_shipped_aesmc_baselines_fit_their_world(name, env_id, objects, margin):
    from torchrl_swb.baselines.aesmc import AESMCWorldModel, load_probe
    from torchrl_swb.pretrained import checkpoint_path

    model = AESMCWorldModel.load(checkpoint_path(name)).eval()
    probe = load_probe(checkpoint_path(f"{name}_probe"))
    assert probe.num_objects == objects
    episodes = heldout_episodes(env_id, num_episodes=2, steps=10, image_size=model.config.image_size)
    actions = episodes["action"] if model.config.num_actions > 0 else None
    torch.manual_seed(0)
    untrained = AESMCWorldModel(model.config).eval()
    with torch.no_grad():
        trained_elbo = model.elbo(episodes["pixels"], actions, num_particles=4,
                                  generator=torch.Generator().manual_seed(0)).elbo.mean()
        untrained_elbo = untrained.elbo(episodes["pixels"], actions, num_particles=4,
                                        generator=torch.Generator().manual_seed(0)).elbo.mean()
    assert trained_elbo > untrained_elbo + margin, (float(trained_elbo), float(untrained_elbo))


# MiniGrid Dynamic Obstacles with flicker 0.5 (README "Your own env"; docs/experiments/own_env.md): the
# shipped model's visible error on 40 held-out episodes at K = 10 is 0.130 (the four obstacles tracked, the
# agent and the goal drawn by the background). Here the 2 of 3 episodes that last 10 steps, K = 4: measured
# 0.137 (the file shipped before: 0.136), an untrained model of its config 0.266 with 1.55 false files a
# step; the bound lies between.
def test_shipped_minigrid_model_tracks_the_obstacles():
    pytest.importorskip("minigrid")
    from torchrl_swb.external import EXAMPLE_ENVS

    recipe = dict(EXAMPLE_ENVS["minigrid_dynamic_obstacles"])
    env_id = recipe.pop("env")
    torch.manual_seed(0)
    model = SWBWorldModel.from_pretrained("minigrid_dynamic_obstacles").eval()
    episodes = heldout_episodes(env_id, num_episodes=3, steps=20, min_steps=10, image_size=model.config.image_size,
                                action_probs=[0.45, 0.45, 0.1], **recipe)
    figures = tracking_figures(model, episodes, num_particles=4, seed=0, min_gap=2)
    assert figures["visible_position_error"] < 0.22, figures
    assert figures["false_files_per_step"] < 0.3, figures


def test_maze_reasoning_files_see_the_goal_cells_under_their_objects():
    """The reasoning table's readout on the shipped model: for every visible object with an active file within 0.1
    (K = 1, 3 fresh episodes of 20 steps), the rendered background that file reads is the goal colour when the
    object stands on a goal cell and not otherwise, on >= 0.9 of those object-steps (the classifier's input is right)."""
    from torchrl_swb import keys
    from torchrl_swb.envs.maze import GOAL_COLOR
    from torchrl_swb.reasoning import READ_GRID, background_under, reasoning_episodes

    model = SWBWorldModel.from_pretrained("maze_reasoning").eval()
    eps = reasoning_episodes(3, 20, seed=47000)
    goal = torch.as_tensor(GOAL_COLOR, dtype=torch.float32) / 255.0
    g = torch.Generator().manual_seed(0)
    belief = model.init_belief((3,), 1)
    right, total, on_goal, on_goal_right = 0, 0, 0, 0
    with torch.no_grad():
        for t in range(20):
            belief, _ = model.filter_step(belief, eps["pixels"][:, t], None, generator=g)
            files = belief[keys.FILES]
            pos = files[keys.POSITION][:, 0]  # [E, N, 2]
            read = background_under(model.background.render(belief[keys.BACKGROUND])[:, 0], pos)
            on_read = (read.unflatten(-1, (3, READ_GRID ** 2)).mean(-1) - goal).norm(dim=-1) < 0.3  # [E, N]
            d = (pos.unsqueeze(-2) - eps["gt_position"][:, t].float().unsqueeze(-3)).norm(dim=-1)  # [E, N, J]
            d = d.masked_fill(~(files[keys.ID][:, 0] > 0).unsqueeze(-1), 9.0)
            dmin, idx = d.min(-2)  # [E, J]
            ok = (dmin < 0.1) & eps["gt_visible"][:, t].bool()
            agree = on_read.gather(-1, idx) == eps["on_goal"][:, t]
            right, total = right + int((agree & ok).sum()), total + int(ok.sum())
            on = ok & eps["on_goal"][:, t]
            on_goal, on_goal_right = on_goal + int(on.sum()), on_goal_right + int((agree & on).sum())
    assert total >= 100 and right / total >= 0.9, (right, total)
    assert on_goal >= 10 and on_goal_right / on_goal >= 0.8, (on_goal_right, on_goal)  # not "never on a goal"
