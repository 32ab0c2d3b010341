"""Physical 3D boxes of objects (paper section 3.3); the module moved to :mod:`dynamicverse.boxes.fit`
(split into fit, stage and evaluate in the next commit)."""

from dynamicverse.boxes.fit import *  # noqa: F403
from dynamicverse.boxes.fit import __all__  # noqa: F401
