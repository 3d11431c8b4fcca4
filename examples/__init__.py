"""The example jobs, installed as ``torchrl_swb.examples`` (the repository's ``examples/`` folder,
mapped by setup.cfg's ``package_dir`` as ``envs/`` is mapped to ``torchrl_swb.envs``), so that a
wheel carries them and their yaml configs.

Each job is a hydra script and a console script (``--help`` says what it does and its options)::

    swb-track     examples/track.py      track held-out episodes with a pretrained model, draw the belief
    swb-pretrain  examples/pretrain.py   pretrain the world model (records its dataset first)
    swb-record    examples/record.py     record a dataset of random-policy episodes
    swb-a2c       examples/a2c.py        A2C on the belief
    swb-ppo       examples/ppo.py        PPO on the belief
    swb-dvrl      examples/dvrl.py       DVRL, the AESMC baseline trained with the agent
    swb-plan      examples/plan.py       plan with a world model in its game (random shooting, MCTS-lite)

``python examples/NAME.py`` (from a checkout) and ``python -m torchrl_swb.examples.NAME`` run the
same job; the RL scripts import their shared code (``rl_common``) relatively when imported as
this package and as a top-level module when run as a file.
"""
