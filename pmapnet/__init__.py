"""pmapnet: P-MapNet's SD-prior model and HD-map prior as a thin PyTorch package, trained and evaluated
on sdprior caches.

Command line: ``pmapnet train | pretrain-mae | eval | predict | bench | export`` (:mod:`pmapnet.cli`). Library,
one layer on the next (``docs/architecture.md``):

- :mod:`pmapnet.config` — the run configuration (TOML tables, validation; torch-free);
- :mod:`pmapnet.registry` — the built-in BEV sources and fusion modes, plug-ins as ``module:Class``;
- :mod:`pmapnet.models` — BEV sources, fusion modes, the SD-prior model, the HD prior;
- :mod:`pmapnet.losses`, :mod:`pmapnet.scoring` — P-MapNet's losses; how outputs are scored;
- :mod:`pmapnet.data` — a torch ``Dataset`` over an sdprior cache, samplers and loaders;
- :mod:`pmapnet.runs` — run directories, the checkpoint format, run kinds (``sd``, ``mae-pretrain``,
  ``refine``);
- :mod:`pmapnet.engine` — the training loop, validation, metrics history, distributed training;
- :mod:`pmapnet.evaluate`, :mod:`pmapnet.predict`, :mod:`pmapnet.bench`, :mod:`pmapnet.export` — what the
  other commands run; :mod:`pmapnet.report` formats results.

At the top level: :class:`BEVSource` (subclass it for your own encoder) and :func:`fit` (train a run from
a config, optionally with a BEV source instance, e.g. in a notebook). They are imported on first use, so
``import pmapnet`` and ``import pmapnet.config`` load no torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ._version import __version__
from .errors import PMapNetError

__all__ = ["BEVSource", "PMapNetError", "__version__", "fit"]

if TYPE_CHECKING:
    from .engine.fit import fit
    from .models.bev import BEVSource


def __getattr__(name: str) -> Any:
    # PEP 562: the two torch-backed names load torch only when used (pmapnet.config must stay torch-free)
    if name == "BEVSource":
        from .models.bev import BEVSource

        return BEVSource
    if name == "fit":
        from .engine.fit import fit

        return fit
    raise AttributeError(f"module 'pmapnet' has no attribute {name!r}")
