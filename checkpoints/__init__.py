"""The shipped model files (``NAME.pt``), installed as the package data of ``torchrl_swb.checkpoints``.

See :mod:`torchrl_swb.pretrained` for what each file is and how to load it.
"""
