#!/usr/bin/env python3
"""The stack across three hosts: network namespaces "rig", "control" and "log" on a private /24.

What it builds (as root; everything is removed at the end, even on failure or Ctrl-C):

* four network namespaces ``fjmh-<pid>-{sw,rig,control,log}``. ``sw`` holds a Linux bridge
  (the switch); each host has an ``eth0`` joined to a port of it by a veth pair (or, with
  ``--loss``, the rig's cable is a userspace relay between two TAP devices that drops that
  share of the UDP datagrams, both ways). Addresses 10.<a>.<b>.1/.2/.3 of a /24 assigned here,
  used only inside these namespaces; nothing is routed anywhere else.
* rig: ``sim`` (or ``--plant bridge``: ``fjm-emulator`` + ``serial_bridge``) and a rig-side
  recorder (what the rig sees: voltages as they arrive, the plant's true state);
  control: ``synergetic``, ``setpoint`` (case 1) and an observer node (the user's terminal
  on that PC: it follows ``/fjm/controller_state``); log: ``fjm-record`` (every contract topic).
* DDS as the README tells users: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (or
  ``--static-peers``: ``ROS_STATIC_PEERS`` = the other hosts), the same private
  ``ROS_DOMAIN_ID`` everywhere, and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: the namespaces share
  one kernel and /dev/shm, so Fast DDS would otherwise pass the samples through shared memory
  and bypass the link under test (on real separate hosts SHM is never used between them).

Faults (``--fault KIND@T ...``), each started T s after the first reference:

* ``rig-partition``: the rig's switch port is detached from the bridge for ``--fault-length``
  (0.3 s): the rig and the other hosts no longer hear each other; then re-attached.
* ``log-partition``: the same for the log host only.
* ``--loss P``: the rig's cable drops a share P of the UDP datagrams for the whole run.

It prints each host's role and address, the sample -> command latency across the link (the
``/joint_states`` stamp to the voltage's arrival at the rig, from the rig-side bag), the case 1
metrics from the log host's bag, the bag's completeness (message counts against 400 Hz, gaps in
the samples' stamps) and, for a fault, what the user sees: the controller's fault and
recovery (code, times), the sim's 0 V after its command timeout, and whether a node had to be
re-enabled or restarted. ``--json FILE`` writes all of it.

Exit status: 0 when the run completed (whatever the numbers), 1 when the stack failed,
77 when this is not root or network namespaces are not available (the test skips then).

Usage::

    sudo .venv/bin/python scripts/multihost.py [--plant sim|bridge] [--duration 8]
        [--fault none|rig-partition|log-partition] [--fault-length 0.3] [--loss 0.05]
        [--static-peers] [--domain N] [--out DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import random
import select
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from fjm_description.dds_env import use_loopback_profile

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CONFIG = REPO / 'fjm_description' / 'config'
PREFIX = 'fjmh-'
HOSTS = ('rig', 'control', 'log')
RATE = 400.0
SKIP = 77
#: SCHED_FIFO priority of the recorder, the rig probe and the observer: below the nodes' 50
TOOL_PRIORITY = 40

# --- the network -----------------------------------------------------------------------------


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(['ip', *args], capture_output=True, text=True, check=check)


def netns_available() -> str:
    """'' when this process can make network namespaces, veth pairs and bridges; else why not."""
    if os.geteuid() != 0:
        return 'not root: network namespaces need CAP_SYS_ADMIN'
    if shutil.which('ip') is None:
        return 'no ip (iproute2) command'
    probe = f'{PREFIX}{os.getpid()}-probe'
    try:
        r = ip('netns', 'add', probe, check=False)
        if r.returncode:
            return f'ip netns add failed: {r.stderr.strip()}'
        r = ip('-n', probe, 'link', 'add', 'br0', 'type', 'bridge', check=False)
        if r.returncode:
            return f'no bridge in a namespace: {r.stderr.strip()}'
        r = ip('-n', probe, 'link', 'add', 'vprobe0', 'type', 'veth', 'peer', 'name', 'vprobe1', check=False)
        if r.returncode:
            return f'no veth pair in a namespace: {r.stderr.strip()}'
        return ''
    finally:
        ip('netns', 'del', probe, check=False)


def remove_stale() -> None:
    """Remove namespaces of earlier runs of this script whose process is gone (killed with SIGKILL)."""
    r = ip('netns', 'list', check=False)
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ''
        if not name.startswith(PREFIX):
            continue
        try:
            pid = int(name[len(PREFIX):].split('-')[0])
        except ValueError:
            continue
        if pid != os.getpid() and not Path(f'/proc/{pid}').exists():
            ip('netns', 'del', name, check=False)


class Network:
    """The switch and the three hosts; :meth:`close` removes every namespace (and so every link)."""

    def __init__(self, lossy_rig: float | None = None, seed: int = 1):
        self.tag = f'{PREFIX}{os.getpid()}'
        self.sw = f'{self.tag}-sw'
        self.ns = {h: f'{self.tag}-{h}' for h in HOSTS}
        rnd = random.Random()
        self.subnet = f'10.{rnd.randint(100, 250)}.{rnd.randint(1, 250)}'
        self.addr = {h: f'{self.subnet}.{i + 1}' for i, h in enumerate(HOSTS)}
        self.relay: subprocess.Popen | None = None
        self.relay_stats = Path(f'/tmp/{self.tag}-relay.json')
        self._closed = False
        atexit.register(self.close)
        try:
            self._build(lossy_rig, seed)
        except Exception:
            self.close()
            raise

    def _build(self, lossy_rig, seed) -> None:
        for ns in (self.sw, *self.ns.values()):
            ip('netns', 'add', ns)
            ip('-n', ns, 'link', 'set', 'lo', 'up')
        # multicast snooping off: DDS discovery multicast reaches every port without an IGMP querier
        ip('-n', self.sw, 'link', 'add', 'br0', 'type', 'bridge', 'mcast_snooping', '0')
        ip('-n', self.sw, 'link', 'set', 'br0', 'up')
        for host, ns in self.ns.items():
            if host == 'rig' and lossy_rig is not None:
                # the rig's cable: a TAP at each end, frames carried by a userspace relay
                ip('-n', ns, 'tuntap', 'add', 'dev', 'eth0', 'mode', 'tap')
                ip('-n', self.sw, 'tuntap', 'add', 'dev', host, 'mode', 'tap')
            else:
                ip('-n', ns, 'link', 'add', 'eth0', 'type', 'veth', 'peer', 'name', host, 'netns', self.sw)
            ip('-n', self.sw, 'link', 'set', host, 'master', 'br0', 'up')
            ip('-n', ns, 'addr', 'add', f'{self.addr[host]}/24', 'dev', 'eth0')
            ip('-n', ns, 'link', 'set', 'eth0', 'up')
            # DDS discovery multicast (239.255.0.1) leaves through eth0: there is no default route
            ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', 'eth0')
        if lossy_rig is not None:
            # the relay is the cable: it must not wait behind the machine's other work
            pre = ['chrt', '-f', str(TOOL_PRIORITY + 5)] if shutil.which('chrt') else []
            self.relay = subprocess.Popen(
                [*pre, sys.executable, str(Path(__file__).resolve()), 'relay', self.ns['rig'], 'eth0', self.sw, 'rig',
                 '--loss', str(lossy_rig), '--seed', str(seed), '--stats', str(self.relay_stats)],
                start_new_session=True)

    def partition(self, host: str) -> None:
        """Detach the host's switch port: its link stays up, nothing reaches it or leaves it."""
        ip('-n', self.sw, 'link', 'set', host, 'nomaster')

    def heal(self, host: str) -> None:
        ip('-n', self.sw, 'link', 'set', host, 'master', 'br0')

    def relay_counts(self) -> dict:
        if self.relay is None:
            return {}
        if self.relay.poll() is None:
            self.relay.send_signal(signal.SIGTERM)
            try:
                self.relay.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.relay.pid, signal.SIGKILL)
                self.relay.wait()
        try:
            return json.loads(self.relay_stats.read_text())
        except (OSError, ValueError):
            return {}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.relay is not None and self.relay.poll() is None:
            try:
                os.killpg(self.relay.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.relay.wait()
        self.relay_stats.unlink(missing_ok=True)
        for ns in (*self.ns.values(), self.sw):
            ip('netns', 'del', ns, check=False)


# --- the relay (a lossy cable in userspace) ----------------------------------------------------

def _enter_netns(name: str) -> None:
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f'/var/run/netns/{name}', os.O_RDONLY)
    try:
        if libc.setns(fd, 0x40000000) != 0:   # CLONE_NEWNET
            raise OSError(ctypes.get_errno(), f'setns {name}')
    finally:
        os.close(fd)


def _open_tap(ns: str, dev: str) -> int:
    import fcntl
    _enter_netns(ns)
    fd = os.open('/dev/net/tun', os.O_RDWR)
    ifr = struct.pack('16sH', dev.encode(), 0x0002 | 0x1000)   # IFF_TAP | IFF_NO_PI
    fcntl.ioctl(fd, 0x400454ca, ifr)                           # TUNSETIFF
    return fd


def relay_main(argv) -> int:
    """Carry Ethernet frames between two TAP devices, dropping a share of the IPv4 UDP datagrams."""
    ap = argparse.ArgumentParser(prog='multihost.py relay')
    ap.add_argument('ns_a')
    ap.add_argument('dev_a')
    ap.add_argument('ns_b')
    ap.add_argument('dev_b')
    ap.add_argument('--loss', type=float, default=0.0)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--stats', required=True)
    a = ap.parse_args(argv)
    fa, fb = _open_tap(a.ns_a, a.dev_a), _open_tap(a.ns_b, a.dev_b)
    peer = {fa: fb, fb: fa}
    rnd = random.Random(a.seed)
    counts = {'udp_forwarded': 0, 'udp_dropped': 0, 'other_forwarded': 0}
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    while not stop:
        try:
            ready, _, _ = select.select([fa, fb], [], [], 0.2)
        except InterruptedError:
            continue
        for fd in ready:
            try:
                frame = os.read(fd, 65536)
            except OSError:
                continue
            # Ethernet type 0x0800 (IPv4), protocol 17 (UDP): DDS traffic; ARP etc. always pass
            if len(frame) > 23 and frame[12:14] == b'\x08\x00' and frame[23] == 17:
                if rnd.random() < a.loss:
                    counts['udp_dropped'] += 1
                    continue
                counts['udp_forwarded'] += 1
            else:
                counts['other_forwarded'] += 1
            try:
                os.write(peer[fd], frame)
            except OSError:
                pass
    Path(a.stats).write_text(json.dumps(counts))
    return 0


# --- the processes -------------------------------------------------------------------------------

#: Fast DDS profile of every node here: UDPv4 only, with socket buffers of ``{size}`` bytes.
FASTDDS_PROFILE = '''<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>fjm_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>{size}</sendBufferSize>
      <receiveBufferSize>{size}</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="fjm_multihost" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>fjm_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
'''


class Host:
    """The processes of one host, each ``ip netns exec NS ...`` in its own process group."""

    def __init__(self, role: str, ns: str, env: dict, logs: Path):
        self.role, self.ns, self.env, self.logs = role, ns, env, logs
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list, pipes: bool = False, fifo: int = 0) -> subprocess.Popen:
        """Start ``argv`` in this host's namespace; ``pipes``: text stdin/stdout pipes (else stdin is closed).

        ``fifo``: SCHED_FIFO priority (``chrt``) for the tools that are not nodes with a
        ``realtime_priority`` of their own (recorder, probe, observer): each host here shares two
        cores with everything else on the machine, a real log host or rig PC would not.
        """
        log = open(self.logs / f'{self.role}-{name}.log', 'wb')
        pre = ['chrt', '-f', str(fifo)] if fifo and shutil.which('chrt') else []
        try:
            p = subprocess.Popen(['ip', 'netns', 'exec', self.ns, *pre, *map(str, argv)], env=self.env,
                                 stdout=subprocess.PIPE if pipes else log, stderr=log, stdin=subprocess.PIPE,
                                 start_new_session=True, cwd=str(REPO), text=pipes, bufsize=1 if pipes else -1)
        finally:
            log.close()
        self.procs.append((name, p))
        return p

    def crashed(self) -> list[str]:
        return [f'{self.role}/{n} (exit {p.returncode})' for n, p in self.procs if p.poll() is not None]

    def stop(self, names=None, timeout: float = 5.0) -> None:
        """SIGINT, then SIGTERM, then SIGKILL, each to the process's own group."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            live = [(n, p) for n, p in self.procs if p.poll() is None and (names is None or n in names)]
            for _, p in live:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            end = time.monotonic() + timeout
            for _, p in live:
                try:
                    p.wait(max(0.1, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass


def ros_args(files, params: dict) -> list[str]:
    out = ['--ros-args']
    for f in files:
        out += ['--params-file', str(f)]
    for k, v in params.items():
        out += ['-p', f'{k}:={str(v).lower() if isinstance(v, bool) else v}']
    return out


OBSERVER = r'''
import json, sys, threading, time
import rclpy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('fjm_observer')
last = {}
def say(**kv):
    kv['t'] = time.monotonic()
    print(json.dumps(kv), flush=True)
def on_ref(msg):
    if 'ref' not in last:
        last['ref'] = 1
        say(event='reference')
def on_state(msg):
    key = (int(msg.data[16]), int(msg.data[17]))
    if last.get('state') != key:
        last['state'] = key
        say(event='state', enabled=key[0], fault=key[1])
node.create_subscription(JointTrajectory, '/fjm/reference', on_ref, 10)
node.create_subscription(Float64MultiArray, '/fjm/controller_state', on_state, 10)
client = node.create_client(SetBool, '/synergetic/enable')
def commands():
    for line in sys.stdin:
        if line.strip() == 'enable' and client.wait_for_service(timeout_sec=5.0):
            fut = client.call_async(SetBool.Request(data=True))
            fut.add_done_callback(lambda f: say(event='enable', success=f.result().success,
                                                message=f.result().message))
threading.Thread(target=commands, daemon=True).start()
from rclpy.experimental import EventsExecutor
ex = EventsExecutor(); ex.add_node(node)
import signal
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1)); signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
while not stop:
    ex.spin_once(timeout_sec=0.1)
'''


RIG_PROBE = r'''
import json, signal, sys, time
import rclpy
from rclpy.qos import QoSProfile, HistoryPolicy, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64, Float64MultiArray
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('fjm_rig_probe')
latest = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
from sensor_msgs.msg import JointState
rec = {'u': [], 'cs': [], 'ts': [], 'js': []}
node.create_subscription(JointState, '/joint_states', lambda m: rec['js'].append(
    (time.time(), m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)), deep)
node.create_subscription(Float64, '/fjm/motor_voltage', lambda m: rec['u'].append(time.time()), latest)
node.create_subscription(Float64MultiArray, '/fjm/controller_state',
                         lambda m: rec['cs'].append((time.time(), m.data[16], m.data[17], m.data[18])), deep)
node.create_subscription(Float64MultiArray, '/fjm/sim/true_state',
                         lambda m: rec['ts'].append((time.time(), m.data[5], m.data[0])), deep)
from rclpy.experimental import EventsExecutor
ex = EventsExecutor(); ex.add_node(node)
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1)); signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
while not stop:
    ex.spin_once(timeout_sec=0.1)
with open(sys.argv[1], 'w') as f:
    json.dump(rec, f)
'''


class Observer:
    """Events of the observer node on the control host: first reference, controller state changes."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.events: list[dict] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            with self._cv:
                self.events.append(ev)
                self._cv.notify_all()

    def wait(self, pred, timeout: float):
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                hit = next((e for e in self.events if pred(e)), None)
                if hit is not None or time.monotonic() > end:
                    return hit
                self._cv.wait(0.1)

    def enable(self) -> None:
        self.proc.stdin.write('enable\n')
        self.proc.stdin.flush()

    def state(self):
        with self._cv:
            st = [e for e in self.events if e['event'] == 'state']
        return st[-1] if st else None


# --- analysis --------------------------------------------------------------------------------------

def read_bag(path: Path) -> dict:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    msgs: dict = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t * 1e-9, reader.deserialize(raw, conn.msgtype)))
    return msgs


def pct(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100 * (len(v) - 1))))] if v else math.nan


def stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def link_latency(rig: dict) -> list[float]:
    """Sample stamp -> the voltage's arrival at the rig, from the rig probe's receipts.

    Each voltage is paired with the controller_state message of the same tick, which the
    controller publishes right after it and which echoes the stamp of the sample it used.
    """
    us, cs = rig.get('u', []), rig.get('cs', [])
    out, j = [], 0
    for t in us:
        while j < len(cs) and cs[j][0] < t:
            j += 1
        if j < len(cs) and cs[j][1] > 0.5:
            out.append(t - cs[j][3])
    return out


def held_republished(states) -> int:
    """How many /fjm/controller_state messages repeat a held tick (the controller's contract).

    A tick held for a late sample publishes its state, and publishes it once more when the sample
    runs it: the held message is the previous one again with only its period changed.
    """
    if not states:
        return 0
    k = states[0].layout.dim[0].label.split(',').index('period')
    held = 0
    for a, b in zip(states, states[1:]):
        if all(x == y for i, (x, y) in enumerate(zip(a.data, b.data)) if i != k):
            held += 1
    return held


def stamp_gaps(samples, period: float = 1 / RATE) -> tuple[int, float]:
    """(samples missing, longest gap s) between consecutive /joint_states stamps."""
    st = sorted(stamp_s(m) for _, m in samples)
    missing, longest = 0, 0.0
    for a, b in zip(st, st[1:]):
        gap = b - a
        longest = max(longest, gap)
        if gap > 1.5 * period:
            missing += int(round(gap / period)) - 1
    return missing, longest


# --- the run ----------------------------------------------------------------------------------------

def run(a) -> dict:
    remove_stale()
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    logs = out / 'logs'
    logs.mkdir(parents=True)
    net = Network(lossy_rig=a.loss if a.loss else None, seed=a.seed)
    hosts: dict[str, Host] = {}
    result: dict = {'plant': a.plant, 'fault': [f'{k}@{t:g}' for k, t in a.fault], 'loss': a.loss, 'domain': a.domain,
                    'subnet': f'{net.subnet}.0/24', 'hosts': {}, 'errors': []}
    try:
        base = dict(os.environ)
        base.update({'ROS_DOMAIN_ID': str(a.domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                     'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4', 'PYTHONUNBUFFERED': '1'})
        base.pop('ROS_STATIC_PEERS', None)
        use_loopback_profile(base)     # SUBNET: takes the loopback-only profile out, if inherited
        if a.socket_buffer:
            # the kernel's default 208 KiB receive buffer holds ~0.1 s of what the log host receives:
            # a recorder that a loaded machine holds up for longer loses datagrams (RcvbufErrors)
            profile = out / 'fastdds.xml'
            profile.write_text(FASTDDS_PROFILE.format(size=a.socket_buffer))
            base['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
            base.pop('FASTDDS_BUILTIN_TRANSPORTS')
        for h in HOSTS:
            env = dict(base)
            if a.static_peers:
                env['ROS_STATIC_PEERS'] = ';'.join(net.addr[o] for o in HOSTS if o != h)
            hosts[h] = Host(h, net.ns[h], env, logs)
        roles = {'rig': f'{"sim" if a.plant == "sim" else "fjm-emulator + serial_bridge"} + rig-side probe',
                 'control': 'synergetic + setpoint + observer', 'log': 'fjm-record'}
        for h in HOSTS:
            result['hosts'][h] = {'namespace': net.ns[h], 'address': net.addr[h], 'role': roles[h]}
            print(f'multihost: {h:8s} {net.addr[h]:15s} {net.ns[h]}: {roles[h]}', flush=True)
        print(f'multihost: ROS_DOMAIN_ID={a.domain}, discovery '
              f'{"ROS_STATIC_PEERS" if a.static_peers else "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET"}, '
              f'transport UDPv4, socket buffers {a.socket_buffer or "default"}'
              f'{f", rig link loss {a.loss:.0%}" if a.loss else ""}', flush=True)
        files = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml']
        from fjm_controller.runner import resolve_scenario
        scen = resolve_scenario('paper-step', a.duration)
        meta = {'fjm.scenario': 'paper-step', 'fjm.duration': f'{a.duration:g}', 'fjm.tracking': 'false',
                'fjm.controller': 'synergetic', 'fjm.plant': a.plant, 'fjm.disturbance': '50'}
        if scen.segments:
            meta['fjm.segments'] = json.dumps(scen.segments)
        rec = [BIN / 'fjm-record', '-o', out / 'bag']
        for k, v in meta.items():
            rec += ['--meta', f'{k}={v}']
        hosts['log'].start('fjm-record', rec, fifo=TOOL_PRIORITY)
        # what the rig's PC sees, received as the sim receives it (a light probe: a recorder lags more)
        hosts['rig'].start('probe', [sys.executable, '-c', RIG_PROBE, out / 'rig.json'], fifo=TOOL_PRIORITY)
        ctl_params = {'stale_timeout': a.stale_timeout} if a.stale_timeout else {}
        hosts['control'].start('synergetic', [BIN / 'synergetic', *ros_args(files + [CONFIG / 'pid.yaml'],
                                                                            ctl_params)])
        obs = Observer(hosts['control'].start('observer', [sys.executable, '-c', OBSERVER], pipes=True,
                                              fifo=TOOL_PRIORITY))
        if a.plant == 'sim':
            hosts['rig'].start('sim', [BIN / 'sim', *ros_args(files[:1], {'disturbance.kind': 'constant',
                                                                          'disturbance.value': 50.0})])
        else:
            link = out / 'emu-tty'
            hosts['rig'].start('fjm-emulator', [BIN / 'fjm-emulator', '--link', link, '--disturbance', '50'])
            end = time.monotonic() + 30
            while not link.exists() and time.monotonic() < end:
                time.sleep(0.05)
            hosts['rig'].start('serial_bridge', [BIN / 'serial_bridge', *ros_args(files, {'port': link})])
        # the user's first step: the controller drives the motor (a start-up stall of this loaded
        # machine may latch a fault before the reference; re-enabled then, as fjm-run does)
        for attempt in range(6):
            st = obs.wait(lambda e: e['event'] == 'state', a.startup_timeout)
            if st is None:
                raise RuntimeError('no /fjm/controller_state on the control host: the stack did not come up')
            time.sleep(1.0)
            st = obs.state()
            if st['enabled'] and not st['fault']:
                break
            if st['fault']:
                obs.enable()
        hosts['control'].start('setpoint', [BIN / 'setpoint', *ros_args([CONFIG / 'synergetic.yaml'],
                                                                        {'profile': 'paper-step',
                                                                         'start_delay': 3.5})])
        ref = obs.wait(lambda e: e['event'] == 'reference', a.startup_timeout)
        if ref is None:
            raise RuntimeError('no /fjm/reference seen on the control host')
        t0 = ref['t']
        faults = []
        for kind, at in a.fault:
            victim = 'rig' if kind == 'rig-partition' else 'log'
            _sleep_until(t0 + at)
            # the times bracket what the `ip` commands did, each of which takes its time on a loaded
            # machine (up to ~0.3 s seen): surely cut in [cut, heal_started], surely whole again after healed
            t_asked = time.monotonic()
            net.partition(victim)
            t_cut = time.monotonic()
            _sleep_until(t_cut + a.fault_length)
            t_heal_start = time.monotonic()
            net.heal(victim)
            t_heal = time.monotonic()
            info = {'kind': kind, 'host': victim, 'asked': t_asked - t0, 'cut': t_cut - t0,
                    'heal_started': t_heal_start - t0, 'healed': t_heal - t0, 'length': t_heal - t_cut,
                    'surely_cut': t_heal_start - t_cut}
            print(f'multihost: {victim} partitioned from t = {t_cut - t0:.3f} s to {t_heal - t0:.3f} s', flush=True)
            if victim == 'rig':
                # the controller's view: a fault, then (fault policy 'recover') running again by itself
                _sleep_until(t_heal + 1.0)
                st = obs.state()
                info['auto_recovered'] = bool(st and st['enabled'] and not st['fault'])
                if not info['auto_recovered']:
                    obs.enable()   # latched: the user re-enables (no node restart)
                    ok = obs.wait(lambda e: e['event'] == 'enable', 10)
                    info['reenabled'] = bool(ok and ok['success'])
            faults.append(info)
        _sleep_until(t0 + a.duration + 0.3)
        crashed = [c for h in hosts.values() for c in h.crashed()]
        if crashed:
            result['errors'].append(f'exited during the run: {", ".join(crashed)}')
        result['restarted_nodes'] = []   # this script never restarts a node; a crash is an error above
        result['observer_events'] = [{**e, 't': round(e['t'] - t0, 4)} for e in obs.events]
        result['faults'] = faults
    finally:
        order = [('control', ['setpoint', 'observer']), ('control', ['synergetic']), ('rig', None), ('log', None)]
        for h, names in order:
            if h in hosts:
                hosts[h].stop(names)
        for h in hosts.values():
            h.stop()
        result['relay'] = net.relay_counts()
        result['udp_receive_buffer_errors'] = {h: udp_rcvbuf_errors(net.ns[h]) for h in HOSTS}
        net.close()
    if result['errors']:
        return result
    analyse(a, out, result, t0)
    return result


def udp_rcvbuf_errors(ns: str) -> int:
    """Datagrams the kernel of namespace ``ns`` dropped because a socket's receive buffer was full."""
    r = subprocess.run(['ip', 'netns', 'exec', ns, 'cat', '/proc/net/snmp'], capture_output=True, text=True)
    rows = [line.split() for line in r.stdout.splitlines() if line.startswith('Udp:')]
    if len(rows) < 2:
        return -1
    return int(dict(zip(rows[0][1:], rows[1][1:])).get('RcvbufErrors', -1))


def _sleep_until(t: float) -> None:
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)


def analyse(a, out: Path, result: dict, t0_mono: float) -> None:
    from fjm_controller.report import make_report
    log = read_bag(out / 'bag')
    rig = json.loads((out / 'rig.json').read_text()) if (out / 'rig.json').is_file() else {}
    t_ref = log['/fjm/reference'][0][0] if log.get('/fjm/reference') else None
    w0, w1 = (t_ref, t_ref + a.duration) if t_ref is not None else (0.0, math.inf)
    counts = {}
    for topic in ('/joint_states', '/fjm/motor_voltage', '/fjm/controller_state', '/fjm/sim/true_state'):
        n = sum(1 for t, _ in log.get(topic, []) if w0 <= t < w1)
        counts[topic] = {'messages': n, 'expected': int(RATE * a.duration)}
    cs = [m for t, m in log.get('/fjm/controller_state', []) if w0 <= t < w1]
    counts['/fjm/controller_state']['held'] = held_republished(cs)
    js = [(t, m) for t, m in log.get('/joint_states', []) if w0 <= t < w1]
    missing, longest = stamp_gaps(js)
    result['bag'] = {'counts': counts, 'joint_states_missing': missing, 'joint_states_longest_gap_s': longest}
    lat = [x for x in link_latency(rig)]
    result['latency'] = {'p50': pct(lat, 50), 'p99': pct(lat, 99), 'max': max(lat) if lat else math.nan,
                         'n': len(lat)}
    try:
        rep = make_report(out / 'bag', out / 'report', title=f'paper-step across hosts ({a.plant})')
        result['metrics'] = rep.metrics
        result['markdown'] = rep.markdown
    except Exception as exc:
        result['errors'].append(f'report failed: {type(exc).__name__}: {exc}')
    for fi in result.get('faults', []):
        fi.update(fault_effects(log, rig, fi, w0))
    events = result.get('observer_events', [])
    result['controller_faults'] = [e for e in events if e['event'] == 'state' and e['fault']]


def fault_effects(log: dict, rig: dict, fi: dict, t_ref: float) -> dict:
    """What the partition did, from the bags: the sim's 0 V, the controller's fault and recovery."""
    out: dict = {}
    cut, heal = t_ref + fi['cut'], t_ref + fi['healed']
    # at the rig, from the sim's own samples (sim time, applied u; not receipt times, which a loaded
    # machine delays): the first 0 V sample of the outage and the last new command before it
    ts = [(row[2], row[1]) for row in rig.get('ts', []) if len(row) > 2]
    offset = _sim_clock_offset(rig)
    if fi['host'] == 'rig' and ts and offset is not None:
        win = [(t, u) for t, u in ts if cut - 0.1 <= t + offset <= heal + 0.3]
        k = next((i for i, (_, u) in enumerate(win) if u == 0.0 and i > 0), None)
        if k is not None:
            j = k - 1
            while j > 0 and win[j - 1][1] == win[j][1]:
                j -= 1
            out['sim_zero_volt_after_last_command_ms'] = (win[k][0] - win[j][0]) * 1e3
            out['sim_zero_volt_for_ms'] = sum(1 for _, u in win[k:] if u == 0.0) * 1e3 / RATE
        else:
            out['sim_zero_volt_after_last_command_ms'] = None
    # the controller (its own messages, recorded on the log host)
    cs = [(t, m.data[16], m.data[17]) for t, m in log.get('/fjm/controller_state', [])]
    fault = next(((t, f) for t, e, f in cs if t >= cut - 0.05 and f), None)
    if fault is not None:
        out['controller_fault_code'] = int(fault[1])
        out['controller_fault_after_cut_ms'] = (fault[0] - cut) * 1e3
        back = next((t for t, e, f in cs if t > fault[0] and e > 0.5 and not f), None)
        out['controller_running_again_after_heal_ms'] = (back - heal) * 1e3 if back is not None else None
    else:
        out['controller_fault_code'] = 0
    js = [(t, m) for t, m in log.get('/joint_states', []) if cut - 0.5 <= t <= heal + 0.5]
    out['log_bag_joint_states_missing_around_fault'] = stamp_gaps(js)[0]
    return out


def _sim_clock_offset(rig: dict):
    """Wall clock minus sim time: each true_state sample paired with the /joint_states sample
    received next to it (the sim publishes both per sample; the stamp is the sample's wall time)."""
    js, ts = rig.get('js', []), [r for r in rig.get('ts', []) if len(r) > 2 and r[2] > 0.0]
    if not js or not ts:
        return None
    import bisect
    rx = [r[0] for r in js]
    diffs = []
    for t_rx, _, t_sim in ts[::20]:
        i = bisect.bisect_left(rx, t_rx)
        i = min(range(max(0, i - 1), min(len(js), i + 1)), key=lambda n: abs(rx[n] - t_rx))
        diffs.append(js[i][1] - t_sim)
    diffs.sort()
    return diffs[len(diffs) // 2]


def print_result(res: dict) -> None:
    lat = res.get('latency') or {}
    if lat:
        print(f'multihost: sample -> command latency across the link (/joint_states stamp -> voltage at the rig): '
              f'p50 {lat["p50"] * 1e3:.3f} ms, p99 {lat["p99"] * 1e3:.3f} ms, max {lat["max"] * 1e3:.3f} ms '
              f'({lat["n"]} ticks)')
    bag = res.get('bag')
    if bag:
        c = ', '.join(f'{t} {v["messages"]}/{v["expected"]}' for t, v in bag['counts'].items())
        print(f'multihost: log-host bag over the run: {c}; /joint_states stamps missing {bag["joint_states_missing"]}, '
              f'longest gap {bag["joint_states_longest_gap_s"] * 1e3:.1f} ms')
    if res.get('udp_receive_buffer_errors'):
        print(f'multihost: UDP datagrams dropped by full receive buffers, per host: {res["udp_receive_buffer_errors"]}')
    if res.get('markdown'):
        print(res['markdown'].rstrip())
    for fi in res.get('faults', []):
        print('multihost: fault: ' + json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in fi.items()}))
    if res.get('relay'):
        r = res['relay']
        n = r.get('udp_forwarded', 0) + r.get('udp_dropped', 0)
        print(f'multihost: relay dropped {r.get("udp_dropped", 0)} of {n} UDP datagrams')
    if res.get('controller_faults'):
        print('multihost: controller fault events: ' + json.dumps(res['controller_faults']))
    for e in res.get('errors', []):
        print(f'multihost: error: {e}', file=sys.stderr)


def _fault(text: str) -> tuple[str, float]:
    kind, _, at = text.partition('@')
    if kind not in ('rig-partition', 'log-partition'):
        raise argparse.ArgumentTypeError(f'{kind!r}: rig-partition or log-partition')
    return kind, float(at or 2.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--plant', choices=('sim', 'bridge'), default='sim')
    p.add_argument('--duration', type=float, default=8.0, help='case 1 length after the first reference, s')
    p.add_argument('--fault', nargs='+', type=_fault, default=[], metavar='KIND@T',
                   help='rig-partition@T or log-partition@T: partition that host T s after the first reference '
                        '(repeatable, in time order)')
    p.add_argument('--fault-length', type=float, default=0.3, help='partition length, s')
    p.add_argument('--loss', type=float, default=0.0, help='share of UDP datagrams the rig link drops (relay)')
    p.add_argument('--seed', type=int, default=1)
    p.add_argument('--static-peers', action='store_true', help='ROS_STATIC_PEERS instead of SUBNET multicast')
    p.add_argument('--socket-buffer', type=int, default=4 * 1024 * 1024, metavar='BYTES',
                   help='UDP socket buffers of Fast DDS (an XML profile; 0: Fast DDS defaults, UDPv4 only); '
                        'at most net.core.rmem_max / wmem_max')
    p.add_argument('--stale-timeout', type=float, default=None, help='controller stale_timeout, s')
    p.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0) or 131)
    p.add_argument('--startup-timeout', type=float, default=60.0)
    p.add_argument('--out', default='/tmp/fjm-multihost')
    p.add_argument('--json', default=None, help='write the results here')
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ['relay']:
        return relay_main(argv[1:])
    a = build_parser().parse_args(argv)
    why = netns_available()
    if why:
        print(f'multihost: cannot build the network here: {why}', file=sys.stderr)
        return SKIP

    def on_signal(signum, _frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_signal)
    try:
        res = run(a)
    except (RuntimeError, KeyboardInterrupt) as exc:
        print(f'multihost: {type(exc).__name__}: {exc}; logs in {Path(a.out) / "logs"}', file=sys.stderr)
        return 1
    print_result(res)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=str) + '\n')
    return 1 if res['errors'] else 0


if __name__ == '__main__':
    sys.exit(main())
