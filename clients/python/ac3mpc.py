"""The ac3mpc wire contract for Python clients: the six messages, the service names and
settings, and the episode-control protocol, on the iceoryx2 Python bindings (0.10).

The contract is docs/messages.md; the Rust definitions are src/ipc/messages.rs. The layouts
here are checked against the Rust ones by tests/python_client.rs (sizes and offsets) and used
by the reference bridge `plant_bridge.py`, which that test runs against the real `ac3-mpc`
and `ac3-agent`.

Units are SI and in the field names. `_cmd` fields are unit commands (a fraction of full
throttle, +1, or full brake, -1), not accelerations; `_cmd_per_s` is a unit command per second.
"""

import ctypes
import time

import iceoryx2 as iox2

# ---- Dimensions, names, enumerations, flags (docs/messages.md) ------------------------------

MPC_HORIZON = 20
HORIZON_POINTS = MPC_HORIZON + 1
STATE_DIM = 5  # [s_x_m, s_y_m, yaw_rad, steer_rad, speed_mps]
INPUT_DIM = 2  # [a_mpc_cmd, steer_rate_radps]
SCENARIO_NAME_LEN = 32
STAGE_COUNT = 6
PERCENTILE_COUNT = 6
STATE_X, STATE_Y, STATE_YAW, STATE_STEER, STATE_SPEED = range(5)

SERVICE_ROOT = "ac3"
EVENT_SUFFIX = "event"
NOTIFY_ATTRIBUTE = "ac3.notify"
INSTANCE_NAME_MAX_LEN = 32

EPISODE_START, EPISODE_STOP, EPISODE_RESET = 1, 2, 3
CONTROLLERS = {"mpc": 0, "ac": 1, "ac2mpc": 2, "ac3mpc": 3, "mpc_dob": 4}
# MpcPlan.status (PlanStatus), by wire value.
PLAN_STATUS = [
    "solved",
    "solved_inaccurate",
    "max_iterations",
    "infeasible",
    "shifted_previous",
    "numerical_error",
    "time_budget_exceeded",
    "dual_infeasible",
    "qp_max_iterations",
    "qp_max_time",
    "qp_non_finite",
    "qp_data_update",
    "invalid_input",
    "unsolved",
]
RUN_STATUS = ["completed", "stopped", "safe_stop", "failed"]
RUN_COMPLETED, RUN_STOPPED, RUN_SAFE_STOP, RUN_FAILED = range(4)


class Flags:
    """The flag bits of PlantState, AgentAction and Command."""

    STATE_TERMINAL = 1 << 0
    STATE_TRUNCATED = 1 << 1
    STATE_COMMAND_HELD = 1 << 2
    STATE_SAFE_STOP = 1 << 3
    STATE_RESET = 1 << 4
    STATE_AWAITING_CONTROLLER = 1 << 5
    ACTION_VALID = 1 << 0
    ACTION_FALLBACK = 1 << 1
    ACTION_EXPLORATION = 1 << 2
    COMMAND_SATURATED = 1 << 0
    COMMAND_MPC_FALLBACK = 1 << 1
    COMMAND_AGENT_FALLBACK = 1 << 2
    COMMAND_SAFE_STOP = 1 << 3
    COMMAND_AGENT_ABSENT = 1 << 4
    SUMMARY_MPC_REFUSED = 1 << 0
    SUMMARY_AGENT_REFUSED = 1 << 1
    SUMMARY_PARTIAL = 1 << 2
    REPORT_FINAL = 1 << 0
    REPORT_REFUSED = 1 << 1


# ---- Messages ------------------------------------------------------------------------------

f64, u64, u32, u8 = ctypes.c_double, ctypes.c_uint64, ctypes.c_uint32, ctypes.c_uint8


class Hop(ctypes.Structure):
    """CLOCK_MONOTONIC stamps of one hop, ns (0 = not stamped)."""

    _fields_ = [("publish_ns", u64), ("receive_ns", u64)]


class PlantState(ctypes.Structure):
    """Plant -> agent, MPC: the measured state at step `seq` and the reference ahead."""

    TOPIC = "plant_state"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("sim_time_s", f64),
        ("state", f64 * STATE_DIM), ("measured_speed_mps", f64), ("accel_mps2", f64),
        ("distance_m", f64), ("ref_speed_mps", f64),
        ("ref_speed_horizon_mps", f64 * HORIZON_POINTS),
        ("flags", u32), ("reserved", u32), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/PlantState/v1"


class AgentAction(ctypes.Structure):
    """Agent -> MPC: the compensation a_rl (unit command) and its rate λ for step `seq`."""

    TOPIC = "agent_action"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("sim_time_s", f64),
        ("a_rl_cmd", f64), ("lambda_cmd_per_s", f64), ("compute_time_ns", u64),
        ("flags", u32), ("reserved", u32), ("rejected_messages", u32),
        ("sequence_errors", u32), ("state_hop", Hop), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/AgentAction/v3"


class MpcPlan(ctypes.Structure):
    """MPC -> agent: the plan of step `seq`; inputs are [a_mpc unit command, steering rad/s]."""

    TOPIC = "mpc_plan"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("sim_time_s", f64),
        ("u_mpc", f64 * INPUT_DIM), ("u_horizon", (f64 * INPUT_DIM) * MPC_HORIZON),
        ("speed_horizon_mps", f64 * HORIZON_POINTS), ("solve_time_ns", u64),
        ("iterations", u32), ("status", u32),
        ("state_hop", Hop), ("action_hop", Hop), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/MpcPlan/v2"


class Command(ctypes.Structure):
    """MPC -> plant: the actuator command for step `seq`. `throttle_brake` in [-1, 1] goes to
    the pedal map as it is, `steer_rate_radps` to the steering."""

    TOPIC = "command"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("sim_time_s", f64),
        ("throttle_brake", f64), ("steer_rate_radps", f64),
        ("a_mpc_cmd", f64), ("a_rl_cmd", f64),
        ("flags", u32), ("reserved", u32), ("upstream_rejected", u32),
        ("upstream_sequence_errors", u32),
        ("agent_state_hop", Hop), ("mpc_state_hop", Hop), ("action_hop", Hop), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/Command/v3"


class EpisodeControl(ctypes.Structure):
    """Launcher -> all services: start, stop or reset an episode."""

    TOPIC = "episode"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("command", u32), ("controller", u32),
        ("seed", u64), ("scenario", u8 * SCENARIO_NAME_LEN), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/EpisodeControl/v2"


class RunSummary(ctypes.Structure):
    """End of episode -> launcher: the figures `ac3 run` prints."""

    TOPIC = "summary"
    _fields_ = [
        ("seq", u64), ("episode_id", u64), ("sim_time_s", f64), ("steps", u64),
        ("rms_speed_error_mps", f64), ("mean_abs_jerk_mps3", f64),
        ("agent_fallbacks", u64), ("mpc_fallbacks", u64), ("safe_stops", u64),
        ("deadline_misses", u64), ("rejected_messages", u64), ("sequence_errors", u64),
        ("clamped_inputs", u64), ("trajectory_hash", u64), ("controller", u32),
        ("status", u32), ("flags", u32), ("reserved", u32),
        ("scenario", u8 * SCENARIO_NAME_LEN),
        ("latency_ns", (u64 * PERCENTILE_COUNT) * STAGE_COUNT),
        ("latency_count", u64 * STAGE_COUNT), ("hop", Hop),
    ]

    @staticmethod
    def type_name():
        return "ac3mpc/RunSummary/v3"


SERVICE_REPORT_FIELDS = [
    ("seq", u64), ("episode_id", u64), ("sim_time_s", f64), ("steps", u64),
    ("agent_fallbacks", u64), ("mpc_fallbacks", u64), ("safe_stops", u64),
    ("rejected_messages", u64), ("sequence_errors", u64), ("clamped_inputs", u64),
    ("pid", u32), ("flags", u32), ("hop", Hop),
]


def _service_report(name, topic, doc):
    """MPC or agent -> plant, launcher: the service's own figures of one episode. One layout
    (`ac3mpc/ServiceReport/v1`) on two topics."""
    return type(name, (ctypes.Structure,), {
        "__doc__": doc, "TOPIC": topic, "_fields_": SERVICE_REPORT_FIELDS,
        "type_name": staticmethod(lambda: "ac3mpc/ServiceReport/v1"),
    })


MpcReport = _service_report("MpcReport", "mpc_report", "The MPC's report.")
AgentReport = _service_report("AgentReport", "agent_report", "The agent's report.")


MESSAGES = [PlantState, AgentAction, MpcPlan, Command, EpisodeControl, RunSummary, MpcReport,
            AgentReport]

# Samples a recorder's subscriber may queue on a data topic (the service's largest subscriber
# buffer); consumers keep the latest value.
RECORDER_BUFFER = 1024

# Publish-subscribe settings per topic: subscriber buffer, largest subscriber buffer (the
# service's subscriber_max_buffer_size), history, max publishers, max subscribers, max nodes.
# Every endpoint must request the same (docs/messages.md). One publisher per topic (the owner;
# subscribers also drop samples of any other publisher).
CHANNEL_SETTINGS = {
    "plant_state": (1, RECORDER_BUFFER, 0, 1, 4, 8),
    "agent_action": (1, RECORDER_BUFFER, 0, 1, 4, 8),
    "mpc_plan": (1, RECORDER_BUFFER, 0, 1, 4, 8),
    "command": (1, RECORDER_BUFFER, 0, 1, 4, 8),
    "episode": (8, 8, 4, 1, 8, 8),
    "summary": (4, 4, 1, 1, 4, 8),
    "mpc_report": (4, 4, 1, 1, 4, 8),
    "agent_report": (4, 4, 1, 1, 4, 8),
}


def scenario_bytes(name):
    """A scenario id as the NUL-padded field: 0-31 bytes of [A-Za-z0-9_.-]."""
    raw = name.encode("ascii")
    if len(raw) >= SCENARIO_NAME_LEN or not all(chr(b).isalnum() or chr(b) in "_.-" for b in raw):
        raise ValueError(f"scenario name {name!r}: 0-31 characters of [A-Za-z0-9_.-]")
    return (u8 * SCENARIO_NAME_LEN)(*raw)


def scenario_str(field):
    return bytes(field).split(b"\0", 1)[0].decode("ascii")


def monotonic_ns():
    """The clock of every `*_ns` stamp."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def check_instance(instance):
    ok = (0 < len(instance) <= INSTANCE_NAME_MAX_LEN
          and all(c.islower() or c.isdigit() or c in "_-" for c in instance)
          and (instance[0].islower() or instance[0].isdigit()))
    if not ok:
        raise ValueError(f"instance name {instance!r}: 1-32 characters of [a-z0-9_-], "
                         "starting with a letter or a digit")
    return instance


def service_name(instance, topic):
    """`ac3/<instance>/<topic>`."""
    return f"{SERVICE_ROOT}/{check_instance(instance)}/{topic}"


def event_service_name(instance, topic):
    """`ac3/<instance>/<topic>/event`."""
    return f"{service_name(instance, topic)}/{EVENT_SUFFIX}"


# ---- Endpoints -----------------------------------------------------------------------------


class Node:
    """This process's iceoryx2 node in an instance. `iox_prefix` must equal the services'
    `--iox-prefix` (default iceoryx2's `iox2_`). `notify`: events endpoints (the services'
    default wait mode `events` or `hybrid`); False for `spin`."""

    def __init__(self, instance, name, iox_prefix=None, notify=True):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.instance = check_instance(instance)
        self.notify = notify
        config = iox2.config.global_config()
        if iox_prefix is not None:
            config.global_cfg.prefix = iox2.FileName.new(iox_prefix)
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(name))
            .config(config)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self._endpoints = []

    def _open(self, message):
        buffer, max_buffer, history, publishers, subscribers, nodes = \
            CHANNEL_SETTINGS[message.TOPIC]
        data = (
            self.node.service_builder(iox2.ServiceName.new(service_name(self.instance, message.TOPIC)))
            .publish_subscribe(message)
            .enable_safe_overflow(True)
            .subscriber_max_buffer_size(max_buffer)
            .history_size(history)
            .subscriber_max_borrowed_samples(1)
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(nodes)
            .open_or_create()
        )
        verifier = iox2.AttributeVerifier.new().require(
            iox2.AttributeKey.new(NOTIFY_ATTRIBUTE),
            iox2.AttributeValue.new("true" if self.notify else "false"),
        )
        event = (
            self.node.service_builder(
                iox2.ServiceName.new(event_service_name(self.instance, message.TOPIC)))
            .event()
            .max_notifiers(publishers)
            .max_listeners(subscribers)
            .max_nodes(nodes)
            .open_or_create_with_attributes(verifier)
        )
        return data, event, buffer

    def publisher(self, message):
        data, event, _ = self._open(message)
        endpoint = Publisher(message, data, event, self.notify)
        self._endpoints.append(endpoint)
        return endpoint

    def subscriber(self, message):
        data, event, buffer = self._open(message)
        endpoint = Subscriber(message, data, event, buffer, self.notify)
        self._endpoints.append(endpoint)
        return endpoint

    def close(self):
        """Releases every port, then the node, so that nothing of this process is left in
        shared memory (also call it on error paths)."""
        for endpoint in reversed(self._endpoints):
            endpoint.close()
        self._endpoints.clear()
        self.node = None


class Publisher:
    """Publishes one message type: stamps `hop.publish_ns`, sends a copy, then notifies."""

    def __init__(self, message, data, event, notify):
        self.message = message
        self.data = data
        self.port = data.publisher_builder().max_loaned_samples(1).create()
        self.notifier = event.notifier_builder().create() if notify else None
        self.event = event

    def send(self, msg):
        """Sends `msg` (its `hop.publish_ns` is set to now); returns how many subscribers got it."""
        msg.hop.publish_ns = monotonic_ns()
        msg.hop.receive_ns = 0
        delivered = self.port.send_copy(msg)
        if self.notifier is not None:
            self.notifier.notify()
        return delivered

    def subscriber_count(self):
        return self.data.dynamic_config.number_of_subscribers

    def update_connections(self):
        """Connects late subscribers and hands them the topic's history."""
        self.port.update_connections()

    def close(self):
        for port in (self.notifier, self.port):
            if port is not None:
                port.delete()
        self.notifier = self.port = None


class Subscriber:
    """Receives one message type as private copies with `hop.receive_ns` stamped."""

    def __init__(self, message, data, event, buffer, notify):
        self.message = message
        self.data = data
        self.port = data.subscriber_builder().buffer_size(buffer).create()
        self.listener = event.listener_builder().create() if notify else None
        self.event = event

    def try_receive(self):
        """The next buffered message, or None."""
        sample = self.port.receive()
        if sample is None:
            return None
        copy = self.message()
        ctypes.memmove(ctypes.byref(copy), sample.payload_ptr, ctypes.sizeof(self.message))
        sample.delete()  # one borrowed sample at most
        copy.hop.receive_ns = monotonic_ns()
        return copy

    def wait(self, deadline_ns, accept=lambda m: True):
        """The next message that `accept` takes, or None at `deadline_ns` (CLOCK_MONOTONIC).
        Others are dropped. Blocks on the topic's event service between polls."""
        while True:
            msg = self.try_receive()
            while msg is not None:
                if accept(msg):
                    return msg
                msg = self.try_receive()
            left_ns = deadline_ns - monotonic_ns()
            if left_ns <= 0:
                return None
            if self.listener is not None:
                # Samples are sent before the notification: a sample that arrived after the
                # last poll has a pending event, so this returns at once.
                self.listener.timed_wait(iox2.Duration.from_nanos(min(left_ns, 50_000_000)))
            else:
                time.sleep(0)

    def publisher_count(self):
        return self.data.dynamic_config.number_of_publishers

    def close(self):
        for port in (self.listener, self.port):
            if port is not None:
                port.delete()
        self.listener = self.port = None


# ---- Episode control (src/runtime/launcher.rs) ---------------------------------------------


class Launcher:
    """Drives episodes of the services through `ac3/<instance>/episode`, as `ac3 run` does:
    a harmless Stop of episode 0 until every expected service receives it (a publisher learns
    of subscribers only on delivery), then Reset (episode id, seed, scenario, controller) and
    Start; Stop ends the episode. The services act on a Reset when their next PlantState
    arrives, so a bridge publishes state 0 right after Start.

    Episode ids only grow on long-lived services (the MPC and the agent refuse a Reset that
    repeats one they began, docs/services.md): `follow_retained` numbers this launcher's
    episodes after the last one the services report."""

    def __init__(self, node, controller):
        if controller not in CONTROLLERS:
            raise ValueError(f"controller {controller!r}: one of {', '.join(CONTROLLERS)}")
        self.controller = CONTROLLERS[controller]
        self.publisher = node.publisher(EpisodeControl)
        self.reports = [node.subscriber(MpcReport), node.subscriber(AgentReport)]
        self.seq = 0
        self.episode_id = 0

    def follow_retained(self, wait_s=0.2):
        """Numbers the next episode after the newest one the MPC and the agent began: their
        report topics retain their last report (a service that has run no episode, its
        announcement of episode 0), which an idle service hands to a new subscriber within
        50 ms. Waits up to `wait_s` for both; returns the id followed (0: none)."""
        deadline = time.monotonic() + wait_s
        seen = [None, None]
        while time.monotonic() < deadline and None in seen:
            for i, sub in enumerate(self.reports):
                msg = sub.try_receive()
                while msg is not None:
                    seen[i] = max(seen[i] or 0, msg.episode_id)
                    msg = sub.try_receive()
            time.sleep(0.01)
        self.episode_id = max(self.episode_id, *(s or 0 for s in seen))
        return self.episode_id

    def _send(self, command, episode_id, scenario="", seed=0):
        self.seq += 1
        msg = EpisodeControl(seq=self.seq, episode_id=episode_id, command=command,
                             controller=self.controller, seed=seed,
                             scenario=scenario_bytes(scenario))
        return self.publisher.send(msg)

    def wait_for_services(self, expected, timeout_s, ready=lambda: True):
        """Probes until `expected` services receive control messages and `ready()` holds. The
        probes are Stops of the last episode id (0 before any), which keeps the next Reset
        within the services' jump bound of them."""
        deadline = time.monotonic() + timeout_s
        while True:
            delivered = self._send(EPISODE_STOP, self.episode_id)
            if delivered >= expected and ready():
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"only {delivered} of {expected} services subscribed to the episode "
                    f"topic within {timeout_s} s")
            time.sleep(0.02)

    def reset(self, scenario, seed, expected):
        """Resets the next episode; returns its id."""
        self.episode_id += 1
        delivered = self._send(EPISODE_RESET, self.episode_id, scenario, seed)
        if delivered < expected:
            raise RuntimeError(f"episode {self.episode_id}: only {delivered} of {expected} "
                               "services received the reset")
        return self.episode_id

    def start(self):
        self._send(EPISODE_START, self.episode_id)

    def stop(self):
        self._send(EPISODE_STOP, self.episode_id)
