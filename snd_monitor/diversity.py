"""Compatibility alias: ``snd_monitor.diversity`` is :mod:`snd_monitor.core.diversity`` (the same module object)."""

import sys

from snd_monitor.core import diversity as _module

sys.modules[__name__] = _module
