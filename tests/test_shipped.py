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


@pytest.mark.parametrize("name, env_id, bound", [("branching_sprites", "swb/BranchingSprites-NoSpawn2-v0", 0.1),
                                                 ("maze", "swb/Maze-v0", 0.1),
                                                 ("foodchase", "swb/FoodChase3D-v0", 0.2)])
def test_shipped_model_tracks_visible_objects(name, env_id, bound):
    torch.manual_seed(0)
    model = SWBWorldModel.from_pretrained(name).eval()
    episodes = heldout_episodes(env_id, num_episodes=3, steps=20, image_size=model.config.image_size)
    figures = tracking_figures(model, episodes, num_particles=4, seed=0)
    assert figures["visible_position_error"] < bound, figures
    assert figures["false_files_per_step"] < 0.3, figures
