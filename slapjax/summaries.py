"""TensorBoard event files for the trainer's scalars: tensorboardX's SummaryWriter, without torch.

tensorboardX.writer imports torch at the top when it is installed (`make install` installs it
for the export), only so that it can accept torch tensors; that import costs 2-10 s of a
2-core machine in every training process, and the trainer logs Python floats. So this module
imports tensorboardX with torch hidden (`sys.modules["torch"] = None` makes `import torch`
raise ImportError, which tensorboardX expects when torch is absent) and puts it back at once:
a later `import torch` in the same process works as usual. Where torch or tensorboardX is
already loaded, it imports tensorboardX as it is.
"""

from __future__ import annotations

import sys


def _tensorboardx():
    if "torch" in sys.modules or "tensorboardX.writer" in sys.modules:
        import tensorboardX

        return tensorboardX
    sys.modules["torch"] = None  # type: ignore[assignment]
    try:
        import tensorboardX
    finally:
        del sys.modules["torch"]
    return tensorboardX


SummaryWriter = _tensorboardx().SummaryWriter
