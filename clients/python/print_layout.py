#!/usr/bin/env python3
"""Prints the layout of every message in ac3mpc.py as ctypes laid it out, in the format of
clients/c/print_layout.c, so that tests/python_client.rs can compare it with the Rust
definitions (nested hops are expanded to `hop.publish_ns`, ...), followed by the services'
sizing per topic (`channel <topic> <buffer> <max buffer> <history> <publishers> <subscribers>
<nodes>`), which only this client prints."""

import ctypes

import ac3mpc as wire
from ac3mpc import Flags


def fields(struct, prefix="", base=0):
    for name, ctype in struct._fields_:
        descriptor = getattr(struct, name)
        offset = base + descriptor.offset
        if isinstance(ctype, type) and issubclass(ctype, ctypes.Structure):
            yield from fields(ctype, f"{prefix}{name}.", offset)
        else:
            yield f"{prefix}{name}", offset, descriptor.size


def main():
    for message in wire.MESSAGES:
        name = message.__name__
        print(f"message {name} {ctypes.sizeof(message)} {ctypes.alignment(message)} "
              f"{message.type_name()}")
        for field, offset, size in fields(message):
            print(f"field {name} {field} {offset} {size}")
    constants = {
        "MPC_HORIZON": wire.MPC_HORIZON, "HORIZON_POINTS": wire.HORIZON_POINTS,
        "STATE_DIM": wire.STATE_DIM, "INPUT_DIM": wire.INPUT_DIM,
        "SCENARIO_NAME_LEN": wire.SCENARIO_NAME_LEN, "STAGE_COUNT": wire.STAGE_COUNT,
        "PERCENTILE_COUNT": wire.PERCENTILE_COUNT, "STATE_X": wire.STATE_X,
        "STATE_Y": wire.STATE_Y, "STATE_YAW": wire.STATE_YAW, "STATE_STEER": wire.STATE_STEER,
        "STATE_SPEED": wire.STATE_SPEED, "INPUT_ACCEL": 0, "INPUT_STEER_RATE": 1,
        "INSTANCE_NAME_MAX_LEN": wire.INSTANCE_NAME_MAX_LEN,
        "EpisodeCommand::Start": wire.EPISODE_START, "EpisodeCommand::Stop": wire.EPISODE_STOP,
        "EpisodeCommand::Reset": wire.EPISODE_RESET,
        "ControllerKind::Mpc": wire.CONTROLLERS["mpc"],
        "ControllerKind::Ac": wire.CONTROLLERS["ac"],
        "ControllerKind::Ac2Mpc": wire.CONTROLLERS["ac2mpc"],
        "ControllerKind::Ac3Mpc": wire.CONTROLLERS["ac3mpc"],
        "ControllerKind::MpcDob": wire.CONTROLLERS["mpc_dob"],
        "RunStatus::Completed": wire.RUN_COMPLETED, "RunStatus::Stopped": wire.RUN_STOPPED,
        "RunStatus::SafeStop": wire.RUN_SAFE_STOP, "RunStatus::Failed": wire.RUN_FAILED,
        "PlantState::FLAG_TERMINAL": Flags.STATE_TERMINAL,
        "PlantState::FLAG_TRUNCATED": Flags.STATE_TRUNCATED,
        "PlantState::FLAG_COMMAND_HELD": Flags.STATE_COMMAND_HELD,
        "PlantState::FLAG_SAFE_STOP": Flags.STATE_SAFE_STOP,
        "PlantState::FLAG_RESET": Flags.STATE_RESET,
        "PlantState::FLAG_AWAITING_CONTROLLER": Flags.STATE_AWAITING_CONTROLLER,
        "PlantState::FLAGS_KNOWN": 0x3f,
        "AgentAction::FLAG_VALID": Flags.ACTION_VALID,
        "AgentAction::FLAG_FALLBACK": Flags.ACTION_FALLBACK,
        "AgentAction::FLAG_EXPLORATION": Flags.ACTION_EXPLORATION,
        "AgentAction::FLAGS_KNOWN": 0x7,
        "Command::FLAG_SATURATED": Flags.COMMAND_SATURATED,
        "Command::FLAG_MPC_FALLBACK": Flags.COMMAND_MPC_FALLBACK,
        "Command::FLAG_AGENT_FALLBACK": Flags.COMMAND_AGENT_FALLBACK,
        "Command::FLAG_SAFE_STOP": Flags.COMMAND_SAFE_STOP,
        "Command::FLAG_AGENT_ABSENT": Flags.COMMAND_AGENT_ABSENT,
        "Command::FLAGS_KNOWN": 0x1f,
        "RunSummary::FLAG_MPC_REFUSED": Flags.SUMMARY_MPC_REFUSED,
        "RunSummary::FLAG_AGENT_REFUSED": Flags.SUMMARY_AGENT_REFUSED,
        "RunSummary::FLAG_PARTIAL": Flags.SUMMARY_PARTIAL,
        "RunSummary::FLAGS_KNOWN": 0x7,
        "ServiceReport::FLAG_FINAL": Flags.REPORT_FINAL,
        "ServiceReport::FLAG_REFUSED": Flags.REPORT_REFUSED,
        "ServiceReport::FLAGS_KNOWN": 0x3,
    }
    for i, status in enumerate(["Solved", "SolvedInaccurate", "MaxIterations", "Infeasible",
                                "ShiftedPrevious", "NumericalError", "TimeBudgetExceeded", "DualInfeasible",
                                "QpMaxIterations", "QpMaxTime", "QpNonFinite", "QpDataUpdate", "InvalidInput", "Unsolved"]):
        assert wire.PLAN_STATUS[i].replace("_", "") == status.lower()
        constants[f"PlanStatus::{status}"] = i
    for i, stage in enumerate(["PlantToAgent", "AgentCompute", "AgentToMpc", "MpcSolve",
                               "MpcToPlant", "EndToEnd"]):
        constants[f"Stage::{stage}"] = i
    for name, value in constants.items():
        print(f"const {name} {value}")
    names = {"SERVICE_ROOT": wire.SERVICE_ROOT, "EVENT_SUFFIX": wire.EVENT_SUFFIX,
             "NOTIFY_ATTRIBUTE": wire.NOTIFY_ATTRIBUTE}
    for message, topic in zip(wire.MESSAGES, ["PlantState", "AgentAction", "MpcPlan",
                                              "Command", "Episode", "Summary", "MpcReport",
                                              "AgentReport"]):
        names[f"Topic::{topic}"] = message.TOPIC
    for name, value in names.items():
        print(f"name {name} {value}")
    for topic, settings in wire.CHANNEL_SETTINGS.items():
        print(f"channel {topic} " + " ".join(str(v) for v in settings))


if __name__ == "__main__":
    main()
