"""Compatibility alias: ``snd_monitor.sampling`` is :mod:`snd_monitor.core.sampling`` (the same module object)."""

import sys

from snd_monitor.core import sampling as _module

sys.modules[__name__] = _module
