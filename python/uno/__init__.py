"""uno: the UnO unsupervised 4D occupancy world model (CVPR 2024) for LiDAR logs.

Subpackages follow the paper: ``data`` (logs, adapters, synthetic world, windows, pseudo-labels),
``model`` (encoder, implicit decoder, heads), ``train``, ``eval`` (metrics, protocols, baselines),
``viz`` and the ``uno`` command line in ``cli``.
"""

from uno_ext import __version__

__all__ = ["__version__"]
