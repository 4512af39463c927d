"""The Fast DDS profile of fjm's processes on one host: user data over UDP on loopback.

Under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` rmw_fastrtps (Jazzy) gives every participant a
shared-memory transport of its own making, whatever ``FASTDDS_BUILTIN_TRANSPORTS`` or a profile
says. The first message a writer sends to another process's shared-memory port opens that port,
and Fast DDS 2.14 checks an existing port's health first: it sleeps ``port_wait_timeout_ms``
(a third of ``healthy_check_timeout_ms``, 1000 ms by default) until every listener of the port
has shown it is alive, in the sending thread and with the writer held. A node that published on
that writer meanwhile waited: the controller's 333-ms ``bad_dt`` stalls when another process
with a reader of its topics started (3 in 30 such starts here; py-spy: ``publish`` ->
``RTPSWriter::send_nts`` -> ``pthread_mutex_lock`` while a Fast DDS receive thread slept).

``config/fastdds_loopback.xml`` gives the participant a default unicast locator on 127.0.0.1
over UDP, so no endpoint announces a shared-memory locator and no port is ever opened (0 stalls
in 30 starts). Processes of other tools on the same domain need the same profile to keep the
stall away when they start (``export FASTRTPS_DEFAULT_PROFILES_FILE=...``, README).
No rclpy import: the runner applies it to its children's environment.
"""

from __future__ import annotations

import os
from typing import MutableMapping

from fjm_description.config import config_path

#: the Fast DDS XML profile with a UDP-only default unicast locator on 127.0.0.1
LOOPBACK_PROFILE = config_path('fastdds_loopback.xml')
PROFILE_VARIABLE = 'FASTRTPS_DEFAULT_PROFILES_FILE'


def use_loopback_profile(env: MutableMapping[str, str] = os.environ) -> bool:
    """Point Fast DDS at :data:`LOOPBACK_PROFILE` in ``env`` where the processes stay on one host.

    Only with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, no ``ROS_STATIC_PEERS`` and Fast DDS
    as the RMW: across hosts the data needs more than loopback. A profile the user set stays;
    ours is taken out of an environment that leaves the host (a child started with SUBNET from a
    LOCALHOST parent). Returns True when ours is in force. Call it before ``rclpy.init``.
    """
    ours = str(LOOPBACK_PROFILE)
    on_one_host = (env.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip().upper() == 'LOCALHOST'
                   and not env.get('ROS_STATIC_PEERS', '').strip()
                   and env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') in ('', 'rmw_fastrtps_cpp'))
    if on_one_host and LOOPBACK_PROFILE.is_file():
        env.setdefault(PROFILE_VARIABLE, ours)
    elif env.get(PROFILE_VARIABLE) == ours:
        del env[PROFILE_VARIABLE]
    return env.get(PROFILE_VARIABLE) == ours


__all__ = ['LOOPBACK_PROFILE', 'PROFILE_VARIABLE', 'use_loopback_profile']
