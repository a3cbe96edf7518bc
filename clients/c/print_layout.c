/*
 * Prints the layout of every message in ac3mpc.h as the C compiler laid it out, one item per
 * line, so that tests/c_header.rs can compare it with the Rust definitions:
 *
 *   message <Name> <size> <alignment> <type name>
 *   field <Name> <field> <offset> <size>
 *   const <Name> <value>
 *   name <Name> <text>
 *
 * Build: cc -std=c11 -Wall -Wextra -pedantic -Werror -I clients/c clients/c/print_layout.c
 */
#include <stdio.h>

#include "ac3mpc.h"

#define MESSAGE(name, t, type_name)                                                           \
    printf("message %s %zu %zu %s\n", name, sizeof(t), (size_t)_Alignof(t), type_name)
#define FIELD(name, t, field)                                                                 \
    printf("field %s %s %zu %zu\n", name, #field, offsetof(t, field), sizeof(((t *)0)->field))
#define CONST(name, value) printf("const %s %llu\n", name, (unsigned long long)(value))
#define NAME(name, value) printf("name %s %s\n", name, value)

int main(void) {
    MESSAGE("PlantState", ac3mpc_plant_state, AC3MPC_PLANT_STATE_TYPE_NAME);
    FIELD("PlantState", ac3mpc_plant_state, seq);
    FIELD("PlantState", ac3mpc_plant_state, episode_id);
    FIELD("PlantState", ac3mpc_plant_state, sim_time_s);
    FIELD("PlantState", ac3mpc_plant_state, state);
    FIELD("PlantState", ac3mpc_plant_state, measured_speed_mps);
    FIELD("PlantState", ac3mpc_plant_state, accel_mps2);
    FIELD("PlantState", ac3mpc_plant_state, distance_m);
    FIELD("PlantState", ac3mpc_plant_state, ref_speed_mps);
    FIELD("PlantState", ac3mpc_plant_state, ref_speed_horizon_mps);
    FIELD("PlantState", ac3mpc_plant_state, flags);
    FIELD("PlantState", ac3mpc_plant_state, reserved);
    FIELD("PlantState", ac3mpc_plant_state, hop.publish_ns);
    FIELD("PlantState", ac3mpc_plant_state, hop.receive_ns);

    MESSAGE("AgentAction", ac3mpc_agent_action, AC3MPC_AGENT_ACTION_TYPE_NAME);
    FIELD("AgentAction", ac3mpc_agent_action, seq);
    FIELD("AgentAction", ac3mpc_agent_action, episode_id);
    FIELD("AgentAction", ac3mpc_agent_action, sim_time_s);
    FIELD("AgentAction", ac3mpc_agent_action, a_rl_cmd);
    FIELD("AgentAction", ac3mpc_agent_action, lambda_cmd_per_s);
    FIELD("AgentAction", ac3mpc_agent_action, compute_time_ns);
    FIELD("AgentAction", ac3mpc_agent_action, flags);
    FIELD("AgentAction", ac3mpc_agent_action, reserved);
    FIELD("AgentAction", ac3mpc_agent_action, rejected_messages);
    FIELD("AgentAction", ac3mpc_agent_action, sequence_errors);
    FIELD("AgentAction", ac3mpc_agent_action, state_hop.publish_ns);
    FIELD("AgentAction", ac3mpc_agent_action, state_hop.receive_ns);
    FIELD("AgentAction", ac3mpc_agent_action, hop.publish_ns);
    FIELD("AgentAction", ac3mpc_agent_action, hop.receive_ns);

    MESSAGE("MpcPlan", ac3mpc_mpc_plan, AC3MPC_MPC_PLAN_TYPE_NAME);
    FIELD("MpcPlan", ac3mpc_mpc_plan, seq);
    FIELD("MpcPlan", ac3mpc_mpc_plan, episode_id);
    FIELD("MpcPlan", ac3mpc_mpc_plan, sim_time_s);
    FIELD("MpcPlan", ac3mpc_mpc_plan, u_mpc);
    FIELD("MpcPlan", ac3mpc_mpc_plan, u_horizon);
    FIELD("MpcPlan", ac3mpc_mpc_plan, speed_horizon_mps);
    FIELD("MpcPlan", ac3mpc_mpc_plan, solve_time_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, iterations);
    FIELD("MpcPlan", ac3mpc_mpc_plan, status);
    FIELD("MpcPlan", ac3mpc_mpc_plan, state_hop.publish_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, state_hop.receive_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, action_hop.publish_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, action_hop.receive_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, hop.publish_ns);
    FIELD("MpcPlan", ac3mpc_mpc_plan, hop.receive_ns);

    MESSAGE("Command", ac3mpc_command, AC3MPC_COMMAND_TYPE_NAME);
    FIELD("Command", ac3mpc_command, seq);
    FIELD("Command", ac3mpc_command, episode_id);
    FIELD("Command", ac3mpc_command, sim_time_s);
    FIELD("Command", ac3mpc_command, throttle_brake);
    FIELD("Command", ac3mpc_command, steer_rate_radps);
    FIELD("Command", ac3mpc_command, a_mpc_cmd);
    FIELD("Command", ac3mpc_command, a_rl_cmd);
    FIELD("Command", ac3mpc_command, flags);
    FIELD("Command", ac3mpc_command, reserved);
    FIELD("Command", ac3mpc_command, upstream_rejected);
    FIELD("Command", ac3mpc_command, upstream_sequence_errors);
    FIELD("Command", ac3mpc_command, agent_state_hop.publish_ns);
    FIELD("Command", ac3mpc_command, agent_state_hop.receive_ns);
    FIELD("Command", ac3mpc_command, mpc_state_hop.publish_ns);
    FIELD("Command", ac3mpc_command, mpc_state_hop.receive_ns);
    FIELD("Command", ac3mpc_command, action_hop.publish_ns);
    FIELD("Command", ac3mpc_command, action_hop.receive_ns);
    FIELD("Command", ac3mpc_command, hop.publish_ns);
    FIELD("Command", ac3mpc_command, hop.receive_ns);

    MESSAGE("EpisodeControl", ac3mpc_episode_control, AC3MPC_EPISODE_CONTROL_TYPE_NAME);
    FIELD("EpisodeControl", ac3mpc_episode_control, seq);
    FIELD("EpisodeControl", ac3mpc_episode_control, episode_id);
    FIELD("EpisodeControl", ac3mpc_episode_control, command);
    FIELD("EpisodeControl", ac3mpc_episode_control, controller);
    FIELD("EpisodeControl", ac3mpc_episode_control, seed);
    FIELD("EpisodeControl", ac3mpc_episode_control, scenario);
    FIELD("EpisodeControl", ac3mpc_episode_control, hop.publish_ns);
    FIELD("EpisodeControl", ac3mpc_episode_control, hop.receive_ns);

    MESSAGE("RunSummary", ac3mpc_run_summary, AC3MPC_RUN_SUMMARY_TYPE_NAME);
    FIELD("RunSummary", ac3mpc_run_summary, seq);
    FIELD("RunSummary", ac3mpc_run_summary, episode_id);
    FIELD("RunSummary", ac3mpc_run_summary, sim_time_s);
    FIELD("RunSummary", ac3mpc_run_summary, steps);
    FIELD("RunSummary", ac3mpc_run_summary, rms_speed_error_mps);
    FIELD("RunSummary", ac3mpc_run_summary, mean_abs_jerk_mps3);
    FIELD("RunSummary", ac3mpc_run_summary, agent_fallbacks);
    FIELD("RunSummary", ac3mpc_run_summary, mpc_fallbacks);
    FIELD("RunSummary", ac3mpc_run_summary, safe_stops);
    FIELD("RunSummary", ac3mpc_run_summary, deadline_misses);
    FIELD("RunSummary", ac3mpc_run_summary, rejected_messages);
    FIELD("RunSummary", ac3mpc_run_summary, sequence_errors);
    FIELD("RunSummary", ac3mpc_run_summary, clamped_inputs);
    FIELD("RunSummary", ac3mpc_run_summary, trajectory_hash);
    FIELD("RunSummary", ac3mpc_run_summary, controller);
    FIELD("RunSummary", ac3mpc_run_summary, status);
    FIELD("RunSummary", ac3mpc_run_summary, flags);
    FIELD("RunSummary", ac3mpc_run_summary, reserved);
    FIELD("RunSummary", ac3mpc_run_summary, scenario);
    FIELD("RunSummary", ac3mpc_run_summary, latency_ns);
    FIELD("RunSummary", ac3mpc_run_summary, latency_count);
    FIELD("RunSummary", ac3mpc_run_summary, hop.publish_ns);
    FIELD("RunSummary", ac3mpc_run_summary, hop.receive_ns);
    MESSAGE("MpcReport", ac3mpc_service_report, AC3MPC_SERVICE_REPORT_TYPE_NAME);
    FIELD("MpcReport", ac3mpc_service_report, seq);
    FIELD("MpcReport", ac3mpc_service_report, episode_id);
    FIELD("MpcReport", ac3mpc_service_report, sim_time_s);
    FIELD("MpcReport", ac3mpc_service_report, steps);
    FIELD("MpcReport", ac3mpc_service_report, agent_fallbacks);
    FIELD("MpcReport", ac3mpc_service_report, mpc_fallbacks);
    FIELD("MpcReport", ac3mpc_service_report, safe_stops);
    FIELD("MpcReport", ac3mpc_service_report, rejected_messages);
    FIELD("MpcReport", ac3mpc_service_report, sequence_errors);
    FIELD("MpcReport", ac3mpc_service_report, clamped_inputs);
    FIELD("MpcReport", ac3mpc_service_report, pid);
    FIELD("MpcReport", ac3mpc_service_report, flags);
    FIELD("MpcReport", ac3mpc_service_report, hop.publish_ns);
    FIELD("MpcReport", ac3mpc_service_report, hop.receive_ns);
    MESSAGE("AgentReport", ac3mpc_service_report, AC3MPC_SERVICE_REPORT_TYPE_NAME);
    FIELD("AgentReport", ac3mpc_service_report, seq);
    FIELD("AgentReport", ac3mpc_service_report, episode_id);
    FIELD("AgentReport", ac3mpc_service_report, sim_time_s);
    FIELD("AgentReport", ac3mpc_service_report, steps);
    FIELD("AgentReport", ac3mpc_service_report, agent_fallbacks);
    FIELD("AgentReport", ac3mpc_service_report, mpc_fallbacks);
    FIELD("AgentReport", ac3mpc_service_report, safe_stops);
    FIELD("AgentReport", ac3mpc_service_report, rejected_messages);
    FIELD("AgentReport", ac3mpc_service_report, sequence_errors);
    FIELD("AgentReport", ac3mpc_service_report, clamped_inputs);
    FIELD("AgentReport", ac3mpc_service_report, pid);
    FIELD("AgentReport", ac3mpc_service_report, flags);
    FIELD("AgentReport", ac3mpc_service_report, hop.publish_ns);
    FIELD("AgentReport", ac3mpc_service_report, hop.receive_ns);

    CONST("MPC_HORIZON", AC3MPC_MPC_HORIZON);
    CONST("HORIZON_POINTS", AC3MPC_HORIZON_POINTS);
    CONST("STATE_DIM", AC3MPC_STATE_DIM);
    CONST("INPUT_DIM", AC3MPC_INPUT_DIM);
    CONST("SCENARIO_NAME_LEN", AC3MPC_SCENARIO_NAME_LEN);
    CONST("STAGE_COUNT", AC3MPC_STAGE_COUNT);
    CONST("PERCENTILE_COUNT", AC3MPC_PERCENTILE_COUNT);
    CONST("STATE_X", AC3MPC_STATE_X);
    CONST("STATE_Y", AC3MPC_STATE_Y);
    CONST("STATE_YAW", AC3MPC_STATE_YAW);
    CONST("STATE_STEER", AC3MPC_STATE_STEER);
    CONST("STATE_SPEED", AC3MPC_STATE_SPEED);
    CONST("INPUT_ACCEL", AC3MPC_INPUT_ACCEL);
    CONST("INPUT_STEER_RATE", AC3MPC_INPUT_STEER_RATE);
    CONST("INSTANCE_NAME_MAX_LEN", AC3MPC_INSTANCE_NAME_MAX_LEN);

    CONST("EpisodeCommand::Start", AC3MPC_EPISODE_START);
    CONST("EpisodeCommand::Stop", AC3MPC_EPISODE_STOP);
    CONST("EpisodeCommand::Reset", AC3MPC_EPISODE_RESET);
    CONST("ControllerKind::Mpc", AC3MPC_CONTROLLER_MPC);
    CONST("ControllerKind::Ac", AC3MPC_CONTROLLER_AC);
    CONST("ControllerKind::Ac2Mpc", AC3MPC_CONTROLLER_AC2MPC);
    CONST("ControllerKind::Ac3Mpc", AC3MPC_CONTROLLER_AC3MPC);
    CONST("ControllerKind::MpcDob", AC3MPC_CONTROLLER_MPC_DOB);
    CONST("PlanStatus::Solved", AC3MPC_PLAN_SOLVED);
    CONST("PlanStatus::SolvedInaccurate", AC3MPC_PLAN_SOLVED_INACCURATE);
    CONST("PlanStatus::MaxIterations", AC3MPC_PLAN_MAX_ITERATIONS);
    CONST("PlanStatus::Infeasible", AC3MPC_PLAN_INFEASIBLE);
    CONST("PlanStatus::ShiftedPrevious", AC3MPC_PLAN_SHIFTED_PREVIOUS);
    CONST("PlanStatus::NumericalError", AC3MPC_PLAN_NUMERICAL_ERROR);
    CONST("PlanStatus::TimeBudgetExceeded", AC3MPC_PLAN_TIME_BUDGET_EXCEEDED);
    CONST("PlanStatus::DualInfeasible", AC3MPC_PLAN_DUAL_INFEASIBLE);
    CONST("PlanStatus::QpMaxIterations", AC3MPC_PLAN_QP_MAX_ITERATIONS);
    CONST("PlanStatus::QpMaxTime", AC3MPC_PLAN_QP_MAX_TIME);
    CONST("PlanStatus::QpNonFinite", AC3MPC_PLAN_QP_NON_FINITE);
    CONST("PlanStatus::QpDataUpdate", AC3MPC_PLAN_QP_DATA_UPDATE);
    CONST("PlanStatus::InvalidInput", AC3MPC_PLAN_INVALID_INPUT);
    CONST("PlanStatus::Unsolved", AC3MPC_PLAN_UNSOLVED);
    CONST("RunStatus::Completed", AC3MPC_RUN_COMPLETED);
    CONST("RunStatus::Stopped", AC3MPC_RUN_STOPPED);
    CONST("RunStatus::SafeStop", AC3MPC_RUN_SAFE_STOP);
    CONST("RunStatus::Failed", AC3MPC_RUN_FAILED);
    CONST("Stage::PlantToAgent", AC3MPC_STAGE_PLANT_TO_AGENT);
    CONST("Stage::AgentCompute", AC3MPC_STAGE_AGENT_COMPUTE);
    CONST("Stage::AgentToMpc", AC3MPC_STAGE_AGENT_TO_MPC);
    CONST("Stage::MpcSolve", AC3MPC_STAGE_MPC_SOLVE);
    CONST("Stage::MpcToPlant", AC3MPC_STAGE_MPC_TO_PLANT);
    CONST("Stage::EndToEnd", AC3MPC_STAGE_E2E);

    CONST("PlantState::FLAG_TERMINAL", AC3MPC_PLANT_STATE_FLAG_TERMINAL);
    CONST("PlantState::FLAG_TRUNCATED", AC3MPC_PLANT_STATE_FLAG_TRUNCATED);
    CONST("PlantState::FLAG_COMMAND_HELD", AC3MPC_PLANT_STATE_FLAG_COMMAND_HELD);
    CONST("PlantState::FLAG_SAFE_STOP", AC3MPC_PLANT_STATE_FLAG_SAFE_STOP);
    CONST("PlantState::FLAG_RESET", AC3MPC_PLANT_STATE_FLAG_RESET);
    CONST("PlantState::FLAG_AWAITING_CONTROLLER", AC3MPC_PLANT_STATE_FLAG_AWAITING_CONTROLLER);
    CONST("PlantState::FLAGS_KNOWN", AC3MPC_PLANT_STATE_FLAGS_KNOWN);
    CONST("AgentAction::FLAG_VALID", AC3MPC_AGENT_ACTION_FLAG_VALID);
    CONST("AgentAction::FLAG_FALLBACK", AC3MPC_AGENT_ACTION_FLAG_FALLBACK);
    CONST("AgentAction::FLAG_EXPLORATION", AC3MPC_AGENT_ACTION_FLAG_EXPLORATION);
    CONST("AgentAction::FLAGS_KNOWN", AC3MPC_AGENT_ACTION_FLAGS_KNOWN);
    CONST("Command::FLAG_SATURATED", AC3MPC_COMMAND_FLAG_SATURATED);
    CONST("Command::FLAG_MPC_FALLBACK", AC3MPC_COMMAND_FLAG_MPC_FALLBACK);
    CONST("Command::FLAG_AGENT_FALLBACK", AC3MPC_COMMAND_FLAG_AGENT_FALLBACK);
    CONST("Command::FLAG_SAFE_STOP", AC3MPC_COMMAND_FLAG_SAFE_STOP);
    CONST("Command::FLAG_AGENT_ABSENT", AC3MPC_COMMAND_FLAG_AGENT_ABSENT);
    CONST("Command::FLAGS_KNOWN", AC3MPC_COMMAND_FLAGS_KNOWN);
    CONST("RunSummary::FLAG_MPC_REFUSED", AC3MPC_RUN_SUMMARY_FLAG_MPC_REFUSED);
    CONST("RunSummary::FLAG_AGENT_REFUSED", AC3MPC_RUN_SUMMARY_FLAG_AGENT_REFUSED);
    CONST("RunSummary::FLAG_PARTIAL", AC3MPC_RUN_SUMMARY_FLAG_PARTIAL);
    CONST("RunSummary::FLAGS_KNOWN", AC3MPC_RUN_SUMMARY_FLAGS_KNOWN);
    CONST("ServiceReport::FLAG_FINAL", AC3MPC_SERVICE_REPORT_FLAG_FINAL);
    CONST("ServiceReport::FLAG_REFUSED", AC3MPC_SERVICE_REPORT_FLAG_REFUSED);
    CONST("ServiceReport::FLAGS_KNOWN", AC3MPC_SERVICE_REPORT_FLAGS_KNOWN);

    NAME("SERVICE_ROOT", AC3MPC_SERVICE_ROOT);
    NAME("EVENT_SUFFIX", AC3MPC_EVENT_SUFFIX);
    NAME("NOTIFY_ATTRIBUTE", AC3MPC_NOTIFY_ATTRIBUTE);
    NAME("Topic::PlantState", AC3MPC_TOPIC_PLANT_STATE);
    NAME("Topic::AgentAction", AC3MPC_TOPIC_AGENT_ACTION);
    NAME("Topic::MpcPlan", AC3MPC_TOPIC_MPC_PLAN);
    NAME("Topic::Command", AC3MPC_TOPIC_COMMAND);
    NAME("Topic::Episode", AC3MPC_TOPIC_EPISODE);
    NAME("Topic::Summary", AC3MPC_TOPIC_SUMMARY);
    NAME("Topic::MpcReport", AC3MPC_TOPIC_MPC_REPORT);
    NAME("Topic::AgentReport", AC3MPC_TOPIC_AGENT_REPORT);
    return 0;
}
