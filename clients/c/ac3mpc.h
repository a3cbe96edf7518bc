/*
 * ac3mpc.h: the six ac3mpc messages as C structs, for clients in C and C++ (a HIL bridge that
 * replaces ac3-plant, a logger, a dashboard) next to the Rust services.
 *
 * The wire contract is docs/messages.md; the Rust definitions are src/ipc/messages.rs.
 * Every size and offset below is checked at compile time (_Static_assert), and
 * tests/c_header.rs compiles a program against this header and compares what it prints with
 * the Rust layouts, so header, docs and code cannot drift apart.
 *
 * Using it with iceoryx2 (0.10): open the publish-subscribe service `ac3/<instance>/<topic>`
 * (AC3MPC_TOPIC_*) with the payload type details {fixed size, AC3MPC_*_TYPE_NAME,
 * sizeof(struct), alignof(struct)} and the user header type details {fixed size, "()", 0, 1},
 * and the settings of docs/messages.md ("Services"); iceoryx2 refuses a mismatch.
 *
 * Units: SI, in the field names. `_cmd` fields are unit commands (a fraction of full throttle,
 * +1, or full brake, -1), not accelerations; `_cmd_per_s` is a unit command per second.
 * Little-endian, natural alignment, no implicit padding (`reserved` fields must be 0).
 */
#ifndef AC3MPC_H
#define AC3MPC_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
#define AC3MPC_STATIC_ASSERT(cond, msg) static_assert(cond, msg)
#define AC3MPC_ALIGNOF(t) alignof(t)
extern "C" {
#else
#define AC3MPC_STATIC_ASSERT(cond, msg) _Static_assert(cond, msg)
#define AC3MPC_ALIGNOF(t) _Alignof(t)
#endif

/* ---- Service names ------------------------------------------------------------------------ */

/* Publish-subscribe service: AC3MPC_SERVICE_ROOT "/" <instance> "/" <topic>; the wake-up event
 * service of a topic appends "/" AC3MPC_EVENT_SUFFIX. Instance: 1-32 characters of [a-z0-9_-],
 * starting with a letter or a digit. */
#define AC3MPC_SERVICE_ROOT "ac3"
#define AC3MPC_EVENT_SUFFIX "event"
#define AC3MPC_INSTANCE_NAME_MAX_LEN 32
#define AC3MPC_TOPIC_PLANT_STATE "plant_state"
#define AC3MPC_TOPIC_AGENT_ACTION "agent_action"
#define AC3MPC_TOPIC_MPC_PLAN "mpc_plan"
#define AC3MPC_TOPIC_COMMAND "command"
#define AC3MPC_TOPIC_EPISODE "episode"
#define AC3MPC_TOPIC_SUMMARY "summary"
#define AC3MPC_TOPIC_MPC_REPORT "mpc_report"
#define AC3MPC_TOPIC_AGENT_REPORT "agent_report"
/* Attribute of every event service: "true" for events/hybrid endpoints, "false" for spin. */
#define AC3MPC_NOTIFY_ATTRIBUTE "ac3.notify"

/* ---- Type names (iceoryx2 checks them; the version changes with layout or meaning) -------- */

#define AC3MPC_PLANT_STATE_TYPE_NAME "ac3mpc/PlantState/v1"
#define AC3MPC_AGENT_ACTION_TYPE_NAME "ac3mpc/AgentAction/v3"
#define AC3MPC_MPC_PLAN_TYPE_NAME "ac3mpc/MpcPlan/v2"
#define AC3MPC_COMMAND_TYPE_NAME "ac3mpc/Command/v3"
#define AC3MPC_EPISODE_CONTROL_TYPE_NAME "ac3mpc/EpisodeControl/v2"
#define AC3MPC_RUN_SUMMARY_TYPE_NAME "ac3mpc/RunSummary/v3"
/* One layout (ac3mpc_service_report) on the topics mpc_report and agent_report. */
#define AC3MPC_SERVICE_REPORT_TYPE_NAME "ac3mpc/ServiceReport/v1"

/* ---- Dimensions --------------------------------------------------------------------------- */

#define AC3MPC_MPC_HORIZON 20          /* N control intervals */
#define AC3MPC_HORIZON_POINTS 21       /* N + 1 predicted points */
#define AC3MPC_STATE_DIM 5             /* [s_x_m, s_y_m, yaw_rad, steer_rad, speed_mps] */
#define AC3MPC_INPUT_DIM 2             /* [a_mpc_cmd, steer_rate_radps] */
#define AC3MPC_SCENARIO_NAME_LEN 32    /* NUL padded, at most 31 bytes of [A-Za-z0-9_.-] */
#define AC3MPC_STAGE_COUNT 6           /* RunSummary.latency_ns rows */
#define AC3MPC_PERCENTILE_COUNT 6      /* columns: p50, p90, p99, p99.9, p99.99, max */

#define AC3MPC_STATE_X 0
#define AC3MPC_STATE_Y 1
#define AC3MPC_STATE_YAW 2
#define AC3MPC_STATE_STEER 3
#define AC3MPC_STATE_SPEED 4
#define AC3MPC_INPUT_ACCEL 0
#define AC3MPC_INPUT_STEER_RATE 1

/* ---- Enumerations (u32 on the wire) ------------------------------------------------------- */

/* EpisodeControl.command; 0 is not a command, so a zeroed message is rejected. */
#define AC3MPC_EPISODE_START 1u
#define AC3MPC_EPISODE_STOP 2u
#define AC3MPC_EPISODE_RESET 3u

/* EpisodeControl.controller, RunSummary.controller. */
#define AC3MPC_CONTROLLER_MPC 0u
#define AC3MPC_CONTROLLER_AC 1u
#define AC3MPC_CONTROLLER_AC2MPC 2u
#define AC3MPC_CONTROLLER_AC3MPC 3u
#define AC3MPC_CONTROLLER_MPC_DOB 4u

/* MpcPlan.status (PlanStatus): one value per solver outcome; see docs/messages.md. */
#define AC3MPC_PLAN_SOLVED 0u
#define AC3MPC_PLAN_SOLVED_INACCURATE 1u
#define AC3MPC_PLAN_MAX_ITERATIONS 2u
#define AC3MPC_PLAN_INFEASIBLE 3u
#define AC3MPC_PLAN_SHIFTED_PREVIOUS 4u
#define AC3MPC_PLAN_NUMERICAL_ERROR 5u
#define AC3MPC_PLAN_TIME_BUDGET_EXCEEDED 6u
#define AC3MPC_PLAN_DUAL_INFEASIBLE 7u
#define AC3MPC_PLAN_QP_MAX_ITERATIONS 8u
#define AC3MPC_PLAN_QP_MAX_TIME 9u
#define AC3MPC_PLAN_QP_NON_FINITE 10u
#define AC3MPC_PLAN_QP_DATA_UPDATE 11u
#define AC3MPC_PLAN_INVALID_INPUT 12u
#define AC3MPC_PLAN_UNSOLVED 13u

/* RunSummary.status. */
#define AC3MPC_RUN_COMPLETED 0u
#define AC3MPC_RUN_STOPPED 1u
#define AC3MPC_RUN_SAFE_STOP 2u
#define AC3MPC_RUN_FAILED 3u

/* RunSummary.latency_ns rows. */
#define AC3MPC_STAGE_PLANT_TO_AGENT 0u
#define AC3MPC_STAGE_AGENT_COMPUTE 1u
#define AC3MPC_STAGE_AGENT_TO_MPC 2u
#define AC3MPC_STAGE_MPC_SOLVE 3u
#define AC3MPC_STAGE_MPC_TO_PLANT 4u
#define AC3MPC_STAGE_E2E 5u

/* ---- Flags -------------------------------------------------------------------------------- */

#define AC3MPC_PLANT_STATE_FLAG_TERMINAL (1u << 0)
#define AC3MPC_PLANT_STATE_FLAG_TRUNCATED (1u << 1)
#define AC3MPC_PLANT_STATE_FLAG_COMMAND_HELD (1u << 2)
#define AC3MPC_PLANT_STATE_FLAG_SAFE_STOP (1u << 3)
#define AC3MPC_PLANT_STATE_FLAG_RESET (1u << 4)
#define AC3MPC_PLANT_STATE_FLAG_AWAITING_CONTROLLER (1u << 5)
#define AC3MPC_PLANT_STATE_FLAGS_KNOWN 0x3fu

#define AC3MPC_AGENT_ACTION_FLAG_VALID (1u << 0)
#define AC3MPC_AGENT_ACTION_FLAG_FALLBACK (1u << 1)
#define AC3MPC_AGENT_ACTION_FLAG_EXPLORATION (1u << 2)
#define AC3MPC_AGENT_ACTION_FLAGS_KNOWN 0x7u

#define AC3MPC_COMMAND_FLAG_SATURATED (1u << 0)
#define AC3MPC_COMMAND_FLAG_MPC_FALLBACK (1u << 1)
#define AC3MPC_COMMAND_FLAG_AGENT_FALLBACK (1u << 2)
#define AC3MPC_COMMAND_FLAG_SAFE_STOP (1u << 3)
#define AC3MPC_COMMAND_FLAG_AGENT_ABSENT (1u << 4)
#define AC3MPC_COMMAND_FLAGS_KNOWN 0x1fu

#define AC3MPC_RUN_SUMMARY_FLAG_MPC_REFUSED (1u << 0)
#define AC3MPC_RUN_SUMMARY_FLAG_AGENT_REFUSED (1u << 1)
#define AC3MPC_RUN_SUMMARY_FLAG_PARTIAL (1u << 2)
#define AC3MPC_RUN_SUMMARY_FLAGS_KNOWN 0x7u

#define AC3MPC_SERVICE_REPORT_FLAG_FINAL (1u << 0)
#define AC3MPC_SERVICE_REPORT_FLAG_REFUSED (1u << 1)
#define AC3MPC_SERVICE_REPORT_FLAGS_KNOWN 0x3u

/* ---- Messages ----------------------------------------------------------------------------- */

/* CLOCK_MONOTONIC stamps of one hop, ns; 0 = not stamped. receive_ns is 0 on the wire for the
 * message's own hop (the receiver stamps its private copy). */
typedef struct ac3mpc_hop {
    uint64_t publish_ns;
    uint64_t receive_ns;
} ac3mpc_hop;

/* Plant -> agent, MPC: the measured state at step seq and the reference ahead. */
typedef struct ac3mpc_plant_state {
    uint64_t seq;                 /* step index i within the episode (0 after reset) */
    uint64_t episode_id;
    double sim_time_s;
    double state[AC3MPC_STATE_DIM]; /* s_x m, s_y m, yaw rad, steer angle rad, speed m/s */
    double measured_speed_mps;
    double accel_mps2;            /* measured longitudinal acceleration */
    double distance_m;            /* travelled along the path */
    double ref_speed_mps;
    double ref_speed_horizon_mps[AC3MPC_HORIZON_POINTS];
    uint32_t flags;               /* AC3MPC_PLANT_STATE_FLAG_* */
    uint32_t reserved;
    ac3mpc_hop hop;
} ac3mpc_plant_state;

/* Agent -> MPC: the compensation for step seq. */
typedef struct ac3mpc_agent_action {
    uint64_t seq;
    uint64_t episode_id;
    double sim_time_s;
    double a_rl_cmd;              /* compensation a_rl, unit command (AC: the whole command) */
    double lambda_cmd_per_s;      /* lambda: bounded rate of change of a_rl, unit command / s */
    uint64_t compute_time_ns;
    uint32_t flags;               /* AC3MPC_AGENT_ACTION_FLAG_* */
    uint32_t reserved;
    uint32_t rejected_messages;
    uint32_t sequence_errors;
    ac3mpc_hop state_hop;
    ac3mpc_hop hop;
} ac3mpc_agent_action;

/* MPC -> agent: the plan of step seq (used by the agent at step seq + 1). */
typedef struct ac3mpc_mpc_plan {
    uint64_t seq;
    uint64_t episode_id;
    double sim_time_s;
    double u_mpc[AC3MPC_INPUT_DIM]; /* a_mpc (unit command in [-1, 1]), steering rate rad/s */
    double u_horizon[AC3MPC_MPC_HORIZON][AC3MPC_INPUT_DIM]; /* same units, k = 0..N-1 */
    double speed_horizon_mps[AC3MPC_HORIZON_POINTS];
    uint64_t solve_time_ns;
    uint32_t iterations;
    uint32_t status;              /* AC3MPC_PLAN_* */
    ac3mpc_hop state_hop;
    ac3mpc_hop action_hop;
    ac3mpc_hop hop;
} ac3mpc_mpc_plan;

/* MPC -> plant: the actuator command for step seq. A bridge applies throttle_brake to its
 * pedal map and steer_rate_radps to the steering as they are. */
typedef struct ac3mpc_command {
    uint64_t seq;                 /* the PlantState.seq answered */
    uint64_t episode_id;
    double sim_time_s;
    double throttle_brake;        /* u = a_mpc + a_rl saturated to [-1, 1]; +1 full throttle */
    double steer_rate_radps;
    double a_mpc_cmd;             /* the MPC's part, unit command */
    double a_rl_cmd;              /* the agent's part applied, unit command (0 on fallback) */
    uint32_t flags;               /* AC3MPC_COMMAND_FLAG_* */
    uint32_t reserved;
    uint32_t upstream_rejected;
    uint32_t upstream_sequence_errors;
    ac3mpc_hop agent_state_hop;
    ac3mpc_hop mpc_state_hop;
    ac3mpc_hop action_hop;
    ac3mpc_hop hop;
} ac3mpc_command;

/* Launcher -> all services: start, stop or reset an episode. */
typedef struct ac3mpc_episode_control {
    uint64_t seq;                 /* message counter of the launcher, from 1 */
    uint64_t episode_id;
    uint32_t command;             /* AC3MPC_EPISODE_* */
    uint32_t controller;          /* AC3MPC_CONTROLLER_* */
    uint64_t seed;
    uint8_t scenario[AC3MPC_SCENARIO_NAME_LEN]; /* e.g. "T3_V", required for Reset */
    ac3mpc_hop hop;
} ac3mpc_episode_control;

/* End of episode -> launcher. */
typedef struct ac3mpc_run_summary {
    uint64_t seq;
    uint64_t episode_id;
    double sim_time_s;
    uint64_t steps;
    double rms_speed_error_mps;
    double mean_abs_jerk_mps3;
    uint64_t agent_fallbacks;
    uint64_t mpc_fallbacks;
    uint64_t safe_stops;
    uint64_t deadline_misses;
    uint64_t rejected_messages;
    uint64_t sequence_errors;
    uint64_t clamped_inputs;      /* a_rl, lambda clamped to the controller's bounds */
    uint64_t trajectory_hash;
    uint32_t controller;          /* AC3MPC_CONTROLLER_* */
    uint32_t status;              /* AC3MPC_RUN_* */
    uint32_t flags;               /* AC3MPC_RUN_SUMMARY_FLAG_* */
    uint32_t reserved;
    uint8_t scenario[AC3MPC_SCENARIO_NAME_LEN];
    uint64_t latency_ns[AC3MPC_STAGE_COUNT][AC3MPC_PERCENTILE_COUNT];
    uint64_t latency_count[AC3MPC_STAGE_COUNT];
    ac3mpc_hop hop;
} ac3mpc_run_summary;

/* MPC or agent -> plant, launcher: the service's own figures of one episode (cumulative from
 * its Reset, per process), on mpc_report / agent_report. episode_id 0 is a service's
 * announcement at start, before its first Reset (FINAL, all counts 0). */
typedef struct ac3mpc_service_report {
    uint64_t seq;
    uint64_t episode_id;
    double sim_time_s;
    uint64_t steps;               /* commands (MPC) or actions (agent) published */
    uint64_t agent_fallbacks;
    uint64_t mpc_fallbacks;
    uint64_t safe_stops;
    uint64_t rejected_messages;
    uint64_t sequence_errors;
    uint64_t clamped_inputs;
    uint32_t pid;
    uint32_t flags;               /* AC3MPC_SERVICE_REPORT_FLAG_* */
    ac3mpc_hop hop;
} ac3mpc_service_report;

/* ---- Compile-time layout checks ----------------------------------------------------------- */

#define AC3MPC_CHECK_SIZE(t, size)                                                            \
    AC3MPC_STATIC_ASSERT(sizeof(t) == (size), #t " must be " #size " bytes");                 \
    AC3MPC_STATIC_ASSERT(AC3MPC_ALIGNOF(t) == 8, #t " must have alignment 8")
#define AC3MPC_CHECK_OFFSET(t, field, offset)                                                 \
    AC3MPC_STATIC_ASSERT(offsetof(t, field) == (offset), #t "." #field " must be at " #offset)

AC3MPC_CHECK_SIZE(ac3mpc_hop, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_hop, publish_ns, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_hop, receive_ns, 8);

AC3MPC_CHECK_SIZE(ac3mpc_plant_state, 288);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, state, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, measured_speed_mps, 64);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, accel_mps2, 72);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, distance_m, 80);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, ref_speed_mps, 88);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, ref_speed_horizon_mps, 96);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, flags, 264);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, reserved, 268);
AC3MPC_CHECK_OFFSET(ac3mpc_plant_state, hop, 272);

AC3MPC_CHECK_SIZE(ac3mpc_agent_action, 96);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, a_rl_cmd, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, lambda_cmd_per_s, 32);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, compute_time_ns, 40);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, flags, 48);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, reserved, 52);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, rejected_messages, 56);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, sequence_errors, 60);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, state_hop, 64);
AC3MPC_CHECK_OFFSET(ac3mpc_agent_action, hop, 80);

AC3MPC_CHECK_SIZE(ac3mpc_mpc_plan, 592);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, u_mpc, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, u_horizon, 40);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, speed_horizon_mps, 360);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, solve_time_ns, 528);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, iterations, 536);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, status, 540);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, state_hop, 544);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, action_hop, 560);
AC3MPC_CHECK_OFFSET(ac3mpc_mpc_plan, hop, 576);

AC3MPC_CHECK_SIZE(ac3mpc_command, 136);
AC3MPC_CHECK_OFFSET(ac3mpc_command, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_command, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_command, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_command, throttle_brake, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_command, steer_rate_radps, 32);
AC3MPC_CHECK_OFFSET(ac3mpc_command, a_mpc_cmd, 40);
AC3MPC_CHECK_OFFSET(ac3mpc_command, a_rl_cmd, 48);
AC3MPC_CHECK_OFFSET(ac3mpc_command, flags, 56);
AC3MPC_CHECK_OFFSET(ac3mpc_command, reserved, 60);
AC3MPC_CHECK_OFFSET(ac3mpc_command, upstream_rejected, 64);
AC3MPC_CHECK_OFFSET(ac3mpc_command, upstream_sequence_errors, 68);
AC3MPC_CHECK_OFFSET(ac3mpc_command, agent_state_hop, 72);
AC3MPC_CHECK_OFFSET(ac3mpc_command, mpc_state_hop, 88);
AC3MPC_CHECK_OFFSET(ac3mpc_command, action_hop, 104);
AC3MPC_CHECK_OFFSET(ac3mpc_command, hop, 120);

AC3MPC_CHECK_SIZE(ac3mpc_episode_control, 80);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, command, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, controller, 20);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, seed, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, scenario, 32);
AC3MPC_CHECK_OFFSET(ac3mpc_episode_control, hop, 64);

AC3MPC_CHECK_SIZE(ac3mpc_run_summary, 512);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, steps, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, rms_speed_error_mps, 32);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, mean_abs_jerk_mps3, 40);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, agent_fallbacks, 48);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, mpc_fallbacks, 56);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, safe_stops, 64);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, deadline_misses, 72);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, rejected_messages, 80);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, sequence_errors, 88);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, clamped_inputs, 96);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, trajectory_hash, 104);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, controller, 112);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, status, 116);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, flags, 120);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, reserved, 124);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, scenario, 128);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, latency_ns, 160);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, latency_count, 448);
AC3MPC_CHECK_OFFSET(ac3mpc_run_summary, hop, 496);

AC3MPC_CHECK_SIZE(ac3mpc_service_report, 104);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, seq, 0);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, episode_id, 8);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, sim_time_s, 16);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, steps, 24);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, agent_fallbacks, 32);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, mpc_fallbacks, 40);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, safe_stops, 48);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, rejected_messages, 56);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, sequence_errors, 64);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, clamped_inputs, 72);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, pid, 80);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, flags, 84);
AC3MPC_CHECK_OFFSET(ac3mpc_service_report, hop, 88);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* AC3MPC_H */
