#!/usr/bin/env python3
"""Reference plant bridge: takes the place of `ac3-plant` next to the unchanged `ac3-mpc` and
`ac3-agent`, with a simple vehicle model of its own where a rig would read its sensors and
drive its actuators.

It is also the launcher (Stop -> Reset -> Start, as `ac3 run --attach` does, numbered after
the services' last episode), runs one episode and prints one JSON object with what happened:
every state published, every command received or missed, the tracking error.

  lockstep: state i is published, the bridge waits for Command[i] (up to --command-timeout-s),
            applies it for one control period of simulated time, publishes state i + 1.
  realtime: a tick every --period-s / --rate-scale of wall time; a command not there by the
            end-to-end budget (--e2e-budget-s) is replaced by the previous one (zero-order
            hold, flagged COMMAND_HELD on the next state, counted as a miss).

Example, with the services started as `ac3-mpc --instance hil1` and
`ac3-agent --instance hil1 --checkpoint checkpoints/ac3mpc/final.safetensors`:

  python3 clients/python/plant_bridge.py --instance hil1 --controller ac3mpc
"""

import argparse
import json
import math
import sys
import time

import ac3mpc as wire
from ac3mpc import Flags


class Vehicle:
    """Kinematic bicycle with a lagged longitudinal response to the pedal command: a stand-in
    for a real vehicle, deliberately not the MPC's model (a different gain per unit command,
    a first-order lag and rolling resistance), so the loop is closed over a model mismatch as
    it is on a rig."""

    def __init__(self, wheelbase_m=2.7, accel_gain_mps2=3.6, lag_s=0.15,
                 rolling_resistance_mps2=0.15, steer_max_rad=0.6, substeps=10):
        self.wheelbase_m = wheelbase_m
        self.accel_gain_mps2 = accel_gain_mps2
        self.lag_s = lag_s
        self.rolling_resistance_mps2 = rolling_resistance_mps2
        self.steer_max_rad = steer_max_rad
        self.substeps = substeps
        self.x_m = self.y_m = self.yaw_rad = self.steer_rad = 0.0
        self.speed_mps = self.accel_mps2 = self.distance_m = 0.0

    def step(self, throttle_brake, steer_rate_radps, dt_s):
        """Applies a command for `dt_s`; returns the mean acceleration over it (m/s²)."""
        h = dt_s / self.substeps
        v0 = self.speed_mps
        for _ in range(self.substeps):
            target = self.accel_gain_mps2 * throttle_brake
            if self.speed_mps > 0.0:
                target -= self.rolling_resistance_mps2
            self.accel_mps2 += (target - self.accel_mps2) * min(1.0, h / self.lag_s)
            self.speed_mps = max(0.0, self.speed_mps + self.accel_mps2 * h)
            if self.speed_mps == 0.0 and self.accel_mps2 < 0.0:
                self.accel_mps2 = 0.0  # brakes hold a standing vehicle, they do not reverse it
            self.steer_rad = max(-self.steer_max_rad,
                                 min(self.steer_max_rad, self.steer_rad + steer_rate_radps * h))
            self.x_m += self.speed_mps * math.cos(self.yaw_rad) * h
            self.y_m += self.speed_mps * math.sin(self.yaw_rad) * h
            self.yaw_rad += self.speed_mps / self.wheelbase_m * math.tan(self.steer_rad) * h
            self.distance_m += self.speed_mps * h
        return (self.speed_mps - v0) / dt_s


class SpeedProfile:
    """Reference speed over travelled distance, piecewise linear between knots (m, m/s)."""

    def __init__(self, knots):
        self.knots = knots

    def speed_at(self, distance_m):
        k = self.knots
        if distance_m <= k[0][0]:
            return k[0][1]
        for (d0, v0), (d1, v1) in zip(k, k[1:]):
            if distance_m <= d1:
                return v0 + (v1 - v0) * (distance_m - d0) / (d1 - d0)
        return k[-1][1]

    def fill_horizon(self, distance_m, ts_s, out):
        """The reference at the MPC's horizon points, each one control period further along at
        the reference speed (as the simulated plant does)."""
        s = distance_m
        for i in range(len(out)):
            v = self.speed_at(s)
            out[i] = v
            s += v * ts_s


DEFAULT_PROFILE = [(0.0, 3.0), (25.0, 3.0), (40.0, 5.0), (70.0, 5.0), (80.0, 4.0)]


def percentile(values, p):
    if not values:
        return 0.0
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(p / 100.0 * (len(ordered) - 1))))]


class Bridge:
    def __init__(self, args):
        self.args = args
        self.node = wire.Node(args.instance, "ac3-plant-bridge", args.iox_prefix,
                              notify=args.wait != "spin")
        self.states = self.node.publisher(wire.PlantState)
        self.commands = self.node.subscriber(wire.Command)
        self.summaries = self.node.publisher(wire.RunSummary)
        self.launcher = wire.Launcher(self.node, args.controller)
        self.vehicle = Vehicle()
        self.profile = SpeedProfile(DEFAULT_PROFILE)
        self.sim_time_s = 0.0

    def close(self):
        self.node.close()

    def state_message(self, seq, episode_id, flags):
        v = self.vehicle
        msg = wire.PlantState(seq=seq, episode_id=episode_id, sim_time_s=self.sim_time_s,
                              measured_speed_mps=v.speed_mps, accel_mps2=self.mean_accel_mps2,
                              distance_m=v.distance_m,
                              ref_speed_mps=self.profile.speed_at(v.distance_m), flags=flags)
        for i, value in enumerate([v.x_m, v.y_m, v.yaw_rad, v.steer_rad, v.speed_mps]):
            msg.state[i] = value
        self.profile.fill_horizon(v.distance_m, self.args.period_s, msg.ref_speed_horizon_mps)
        return msg

    def run(self):
        a = self.args
        expected = 1 if a.controller == "mpc" else 2
        # Services that ran other clients' episodes refuse a repeated id.
        self.launcher.follow_retained()
        # Every controller process subscribes to the states and the MPC publishes commands
        # before its first state can be answered.
        self.launcher.wait_for_services(
            expected, a.startup_timeout_s,
            ready=lambda: (self.states.subscriber_count() >= expected
                           and self.commands.publisher_count() >= 1))
        episode_id = self.launcher.reset(a.scenario, a.seed, expected)
        self.launcher.start()

        steps = round(a.duration_s / a.period_s)
        tick_s = a.period_s / a.rate_scale
        realtime = a.mode == "realtime"
        self.mean_accel_mps2 = 0.0
        last = (0.0, 0.0)
        held_last = False
        report = {"mode": a.mode, "controller": a.controller, "episode_id": episode_id,
                  "states": 0, "commands": 0, "missed": 0, "held": 0, "out_of_order": 0,
                  "agent_fallbacks": 0, "mpc_fallbacks": 0, "safe_stops": 0,
                  "max_abs_a_rl_cmd": 0.0, "max_abs_throttle_brake": 0.0}
        errors, e2e_us = [], []
        next_tick = time.monotonic()
        status = wire.RUN_COMPLETED
        for seq in range(steps):
            if realtime:
                next_tick += tick_s
            flags = Flags.STATE_RESET if seq == 0 else 0
            if held_last:
                flags |= Flags.STATE_COMMAND_HELD
            state = self.state_message(seq, episode_id, flags)
            errors.append(self.vehicle.speed_mps - state.ref_speed_mps)
            self.states.send(state)
            report["states"] += 1
            budget_s = a.e2e_budget_s if realtime else a.command_timeout_s
            deadline_ns = state.hop.publish_ns + int(budget_s * 1e9)

            def answers(c):
                if c.episode_id == episode_id and c.seq < seq:
                    report["out_of_order"] += 1
                return c.episode_id == episode_id and c.seq == seq

            command = self.commands.wait(deadline_ns, answers)
            if command is None:
                if not realtime:
                    status = wire.RUN_FAILED
                    report["error"] = (f"no command for state {seq} within "
                                       f"{a.command_timeout_s} s")
                    report["missed"] += 1
                    break
                report["missed"] += 1
                report["held"] += 1
                held_last = True
            else:
                report["commands"] += 1
                held_last = False
                e2e_us.append((command.hop.receive_ns - state.hop.publish_ns) / 1e3)
                last = (command.throttle_brake, command.steer_rate_radps)
                report["agent_fallbacks"] += bool(command.flags & Flags.COMMAND_AGENT_FALLBACK)
                report["mpc_fallbacks"] += bool(command.flags & Flags.COMMAND_MPC_FALLBACK)
                report["max_abs_a_rl_cmd"] = max(report["max_abs_a_rl_cmd"], abs(command.a_rl_cmd))
                report["max_abs_throttle_brake"] = max(report["max_abs_throttle_brake"],
                                                       abs(command.throttle_brake))
                if command.flags & Flags.COMMAND_SAFE_STOP:
                    report["safe_stops"] += 1
                    status = wire.RUN_SAFE_STOP
                    last = (-1.0, 0.0)
            self.mean_accel_mps2 = self.vehicle.step(last[0], last[1], a.period_s)
            self.sim_time_s += a.period_s
            if status == wire.RUN_SAFE_STOP:
                break
            if realtime:
                time.sleep(max(0.0, next_tick - time.monotonic()))

        terminal = self.state_message(report["states"], episode_id, Flags.STATE_TERMINAL)
        self.states.send(terminal)
        self.launcher.stop()
        settle = int(round(a.settle_s / a.period_s))
        settled = errors[settle:]
        report.update({
            "status": wire.RUN_STATUS[status],
            "sim_time_s": self.sim_time_s,
            "distance_m": self.vehicle.distance_m,
            "final_speed_mps": self.vehicle.speed_mps,
            "final_ref_speed_mps": self.profile.speed_at(self.vehicle.distance_m),
            "rms_speed_error_mps": math.sqrt(sum(e * e for e in errors) / max(1, len(errors))),
            "settled_rms_speed_error_mps":
                math.sqrt(sum(e * e for e in settled) / max(1, len(settled))),
            "settled_max_abs_speed_error_mps": max((abs(e) for e in settled), default=0.0),
            "e2e_us": {"p50": percentile(e2e_us, 50), "p99": percentile(e2e_us, 99),
                       "max": max(e2e_us, default=0.0)},
        })
        summary = wire.RunSummary(
            seq=1, episode_id=episode_id, sim_time_s=self.sim_time_s, steps=report["states"],
            rms_speed_error_mps=report["rms_speed_error_mps"],
            agent_fallbacks=report["agent_fallbacks"], mpc_fallbacks=report["mpc_fallbacks"],
            safe_stops=report["safe_stops"], deadline_misses=report["missed"],
            controller=wire.CONTROLLERS[a.controller], status=status,
            scenario=wire.scenario_bytes(a.scenario))
        self.summaries.send(summary)
        return report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--instance", default="default", help="ac3/<instance>/... (default: default)")
    p.add_argument("--iox-prefix", default=None,
                   help="iceoryx2 resource prefix, as the services' --iox-prefix")
    p.add_argument("--controller", default="ac3mpc", choices=sorted(wire.CONTROLLERS))
    p.add_argument("--mode", default="lockstep", choices=["lockstep", "realtime"],
                   help="as the services' --mode")
    p.add_argument("--wait", default="events", choices=["events", "hybrid", "spin"],
                   help="as the services' --wait (events and hybrid notify; spin does not)")
    p.add_argument("--scenario", default="T3_V",
                   help="scenario id sent with the Reset (the MPC and the agent use only the "
                        "states; default T3_V)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration-s", type=float, default=20.0, help="episode length (default 20)")
    p.add_argument("--period-s", type=float, default=0.1,
                   help="control period, must equal the services' (default 0.1)")
    p.add_argument("--rate-scale", type=float, default=1.0,
                   help="realtime: ticks this many times faster than the control period")
    p.add_argument("--e2e-budget-s", type=float, default=0.08,
                   help="realtime: state published -> command, else hold (default 0.08)")
    p.add_argument("--command-timeout-s", type=float, default=10.0,
                   help="lockstep: longest wait for a command before failing (default 10)")
    p.add_argument("--startup-timeout-s", type=float, default=30.0)
    p.add_argument("--settle-s", type=float, default=5.0,
                   help="start of the settled part of the tracking figures (default 5)")
    args = p.parse_args(argv)
    bridge = Bridge(args)
    try:
        report = bridge.run()
    finally:
        bridge.close()
    print(json.dumps(report))
    return 0 if report["status"] == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
