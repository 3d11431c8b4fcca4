"""TensorDict keys of the belief, spelled once.

The belief of Structured World Belief (paper §3, §4.2) is a TensorDict of batch ``[*B, K]``::

    belief
    ├── files        TensorDict, batch [*B, K, N]   one object file per (particle k, slot n)
    │   ├── id               long  [*B, K, N]       0 = inactive, ids unique within a particle
    │   ├── visible          bool  [*B, K, N]       z^vis
    │   ├── position         float [*B, K, N, 2]
    │   ├── scale            float [*B, K, N, 2]
    │   ├── depth            float [*B, K, N, 1]
    │   ├── velocity         float [*B, K, N, 2]    position offset (appendix "velocity offset")
    │   ├── what             float [*B, K, N, 32]
    │   ├── dynamics         float [*B, K, N, 8]
    │   ├── hidden           float [*B, K, N, 128]  RNN state h
    │   └── invisible_steps  long  [*B, K, N]       counter for the optional deletion rule
    ├── log_weights  float [*B, K]                  log of the normalised particle weights
    ├── next_id      long  [*B, K]                  the next id each particle hands out
    └── background   float [*B, K, Dbg]

Import the constants, never the strings:

>>> from torchrl_swb import keys
>>> (keys.BELIEF, keys.FILES, keys.ID)
('belief', 'files', 'id')
>>> (keys.FILES, keys.POSITION) in [(keys.FILES, f) for f in keys.FILE_FIELDS]
True
"""
from __future__ import annotations

__all__ = [
    "BELIEF",
    "FILES",
    "LOG_WEIGHTS",
    "BACKGROUND",
    "NEXT_ID",
    "ID",
    "VISIBLE",
    "POSITION",
    "SCALE",
    "DEPTH",
    "VELOCITY",
    "WHAT",
    "DYNAMICS",
    "HIDDEN",
    "INVISIBLE_STEPS",
    "VELOCITY_SMOOTH",
    "APPEARANCE_CLOCK",
    "BRANCH_MOTION",
    "FILE_FIELDS",
]

# --- The belief and its top-level entries (batch [*B, K]) ------------------------------------
#: The belief entry an env transform writes into the TorchRL tensordict.
BELIEF = "belief"
#: Nested TensorDict of object files, batch ``[*B, K, N]``.
FILES = "files"
#: Log of the normalised particle weights, ``[*B, K]``.
LOG_WEIGHTS = "log_weights"
#: Background state per particle, ``[*B, K, Dbg]`` (appendix "background").
BACKGROUND = "background"
#: Next id a particle hands out, long ``[*B, K]``; only grows, so ids are never reused.
NEXT_ID = "next_id"

# --- Fields of one object file (under FILES, batch [*B, K, N]); paper §3 "Object Files" ------
#: Object ID, long; 0 means the file is inactive (paper: ID = null).
ID = "id"
#: Visibility z^vis, bool.
VISIBLE = "visible"
#: Position of the object, 2 values.
POSITION = "position"
#: Scale of the glimpse box, 2 values.
SCALE = "scale"
#: Depth for compositing, 1 value.
DEPTH = "depth"
#: Velocity: the position offset per step, 2 values.
VELOCITY = "velocity"
#: Appearance latent ("what"), 32 values in the paper.
WHAT = "what"
#: Dynamics latent, 8 values in the paper.
DYNAMICS = "dynamics"
#: RNN hidden state h of the file, 128 values in the paper.
HIDDEN = "hidden"
#: Number of consecutive steps the file has been invisible, long.
INVISIBLE_STEPS = "invisible_steps"

#: Optional (``FilterConfig.velocity_smoothing`` > 0): the bias-corrected running mean of the file's
#: velocity over consecutive visible steps, 3 values (β-weighted sum x, y and its weight; not in the paper).
VELOCITY_SMOOTH = "velocity_smooth"

#: Optional (``SWBConfig.appearance_clock_dim`` C > 0): the state of the file's appearance clock,
#: C values (the recurrent predictor of a hidden file's `what`; not in the paper).
APPEARANCE_CLOCK = "appearance_clock"

#: Optional (``SWBConfig.branch_motion`` B > 0): the state of the file's branch motion prior,
#: ``[B, C + 3]`` (per branch: its recurrent state, mean position and log weight; not in the paper).
BRANCH_MOTION = "branch_motion"

#: Every field of an object file, in the order of the tree above.
FILE_FIELDS: tuple[str, ...] = (
    ID,
    VISIBLE,
    POSITION,
    SCALE,
    DEPTH,
    VELOCITY,
    WHAT,
    DYNAMICS,
    HIDDEN,
    INVISIBLE_STEPS,
)
