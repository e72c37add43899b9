"""Compatibility alias: ``snd_monitor.policy`` is :mod:`snd_monitor.core.policy`` (the same module object)."""

import sys

from snd_monitor.core import policy as _module

sys.modules[__name__] = _module
