"""Online adaptation (issue 17): a trained run that learns a new kitchen while it streams.

`Adapter` (slapjax.online.adapter) takes `events` (frames, task segments) and keeps
predicting; `checkpoint` saves and restores its state; `AdapterConfig` its budgets.

Importing this package imports nothing else: the names below load their module on first
use, so a producer of the stream (`data_pipeline.stream` imports `slapjax.online.events`,
numpy only) never loads the adapter and its JAX, model and checkpoint modules.
"""

from __future__ import annotations

from slapjax import lazy

_LAZY = {
    "Adapter": "slapjax.online.adapter",
    "Published": "slapjax.online.adapter",
    "AdapterConfig": "slapjax.online.config",
    "Frame": "slapjax.online.events",
    "StreamEnd": "slapjax.online.events",
    "StreamStart": "slapjax.online.events",
    "TaskEvent": "slapjax.online.events",
}

__all__ = sorted(_LAZY)

__getattr__, __dir__ = lazy.attach(__name__, _LAZY)
