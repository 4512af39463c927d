"""On one host the nodes send their data over UDP on loopback, and no node opens another's shared-memory port.

Opening a port runs Fast DDS's health check of it, which sleeps up to 333 ms in the sending thread
with the writer held: the controller's tick stalled that long when another process with a reader
of its topics started (3 of 30 starts without the profile, none of 30 with it; README, thirteenth
session). The profile is ``fjm_description/config/fastdds_loopback.xml`` (:mod:`fjm_description.dds_env`).
"""

from __future__ import annotations

import pytest

from fjm_description.dds_env import LOOPBACK_PROFILE, PROFILE_VARIABLE, use_loopback_profile

pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

LOCAL = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_on_one_host_the_loopback_profile_is_used():
    env = dict(LOCAL)
    assert use_loopback_profile(env)
    assert env[PROFILE_VARIABLE] == str(LOOPBACK_PROFILE) and LOOPBACK_PROFILE.is_file()
    assert '<address>127.0.0.1</address>' in LOOPBACK_PROFILE.read_text()


@pytest.mark.parametrize('env', [
    {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'},
    {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': '10.0.0.2'},
    {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'},
    {},
])
def test_across_hosts_or_without_fast_dds_it_is_not_and_an_inherited_one_is_taken_out(env):
    env = dict(env, **{PROFILE_VARIABLE: str(LOOPBACK_PROFILE)})   # inherited from a LOCALHOST parent
    assert not use_loopback_profile(env)
    assert PROFILE_VARIABLE not in env


def test_a_profile_the_user_set_stays():
    env = dict(LOCAL, **{PROFILE_VARIABLE: '/etc/my_fastdds.xml'})
    assert not use_loopback_profile(env)
    assert env[PROFILE_VARIABLE] == '/etc/my_fastdds.xml'
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', PROFILE_VARIABLE: '/etc/my_fastdds.xml'}
    use_loopback_profile(env)
    assert env[PROFILE_VARIABLE] == '/etc/my_fastdds.xml'


def _shm_ports_mapped(pid: int) -> list:
    with open(f'/proc/{pid}/maps') as f:
        return sorted({line.split()[-1] for line in f if '/dev/shm/fastrtps_port' in line})


def test_the_controller_sends_to_its_readers_without_opening_a_shared_memory_port(procs):
    pytest.importorskip('rclpy')
    from nodeproc import CONFIG, Probe
    from std_msgs.msg import Float64MultiArray
    sim = procs.start('sim', params_files=[CONFIG / 'plant.yaml'])
    ctl = procs.start('synergetic', params_files=[CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml'])
    with Probe('shm_probe') as probe:
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        # the controller has sent to the sim (its voltage) and to this probe by then
        procs.wait_for(lambda: len(state) > 200, 60, 'the controller to tick and reach the probe')
        assert sim.alive() and ctl.alive()
        assert _shm_ports_mapped(ctl.pid) == [], 'the controller opened shared-memory ports'
        assert _shm_ports_mapped(sim.pid) == [], 'the sim opened shared-memory ports'
