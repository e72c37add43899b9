"""Test-wide setup: DDS on loopback with a per-run ROS_DOMAIN_ID, and helpers for tests that need the workspace.

Every process the tests start inherits this environment (subprocesses must be given ``ros_env()``, never a
hand-built env, because the ROS wheels' bootstrapper re-executes Python with its own LD_LIBRARY_PATH).
"""

from __future__ import annotations

import os
import random

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
if "SND_TEST_DOMAIN_ID" not in os.environ:
    # One domain per pytest run; 1..101 stays inside the port range FastDDS can use on one host.
    os.environ["SND_TEST_DOMAIN_ID"] = str(random.Random(os.getpid() ^ int.from_bytes(os.urandom(2))).randint(1, 101))
os.environ["ROS_DOMAIN_ID"] = os.environ["SND_TEST_DOMAIN_ID"]
os.environ.setdefault("PYTHONUNBUFFERED", "1")
