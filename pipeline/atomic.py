"""Re-export of :mod:`wick.io.atomic` (atomic file writing lives in io/, below pipeline/)."""

from wick.io.atomic import *  # noqa: F401,F403
from wick.io.atomic import __all__  # noqa: F401
