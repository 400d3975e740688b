"""`SlapModel`: the name earlier code used for a trained run; it is `slapjax.run.Run`."""

from slapjax.run import Run as SlapModel

__all__ = ["SlapModel"]
