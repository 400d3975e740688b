"""Online adaptation (issue 17): a trained run that learns a new kitchen while it streams.

`Adapter` (slapjax.online.adapter) takes `events` (frames, task segments) and keeps
predicting; `checkpoint` saves and restores its state; `AdapterConfig` its budgets.
"""

from slapjax.online.adapter import Adapter, Published
from slapjax.online.config import AdapterConfig
from slapjax.online.events import Frame, StreamEnd, StreamStart, TaskEvent

__all__ = [
    "Adapter",
    "AdapterConfig",
    "Frame",
    "Published",
    "StreamEnd",
    "StreamStart",
    "TaskEvent",
]
