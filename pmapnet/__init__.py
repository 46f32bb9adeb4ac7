"""pmapnet: P-MapNet's SD-prior model and HD-map prior as a thin PyTorch package, trained and evaluated
on sdprior caches.

Command line: ``pmapnet train | pretrain-mae | eval | predict | bench`` (:mod:`pmapnet.cli`). Library:

- :mod:`pmapnet.models` — the SD-prior model (``ModelConfig``, ``build_model``) and its BEV sources; the
  HD prior (``MAEConfig``, ``MapMAE``, masking, ``RefinedPMapNet``: S+H);
- :mod:`pmapnet.run_model` — the three kinds of run (``sd``, ``mae-pretrain``, ``refine``) and their models;
- :mod:`pmapnet.losses` — P-MapNet's losses;
- :mod:`pmapnet.config` — the run configuration (TOML: ``[model]``, ``[loss]``, ``[data]``, ``[optim]``,
  ``[train]``, ``[mae]``, ``[refine]``);
- :mod:`pmapnet.data` — a torch ``Dataset`` over an sdprior cache (online SD misalignment, cached BEV);
- :mod:`pmapnet.train`, :mod:`pmapnet.evaluate`, :mod:`pmapnet.predict` — what the commands run.

Submodules are imported on use, so ``import pmapnet`` stays cheap.
"""

from __future__ import annotations

from .errors import PMapNetError

__version__ = "0.1.0"

__all__ = ["PMapNetError", "__version__"]
