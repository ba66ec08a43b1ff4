"""Datasets and data generation.

``schema`` (the item schema), ``dtu`` (DTU training and test layouts, the IGEV-MVS protocol; its
``MVSTestDataset`` feeds :func:`mocha_mvs.inference.run_mvs`), ``stereo_datasets``, ``transforms``,
``splits`` (the standard DTU scan lists), ``view_selection`` (MVSNet score) and ``synthetic``
(``mocha synth``: DTU-format scenes with exact ground truth). Import the submodules directly.
"""
