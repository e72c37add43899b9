"""Compatibility alias: ``snd_monitor.analyze`` is :mod:`snd_monitor.tools.analyze`` (the same module object)."""

import sys

from snd_monitor.tools import analyze as _module

sys.modules[__name__] = _module
