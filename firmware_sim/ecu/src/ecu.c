#include "ecu.h"

#include <math.h>
#include <stddef.h>

#include "../generated/lap_e2e.h"
#include "../generated/lap_vehicle.h"
#include "limits.h"

/* The control period is the cycle of the fastest message the ECU sends. */
#define ECU_PERIOD_MS (LAP_E2E_CYCLE_MS_VEHICLE_STATE)
#define US_PER_MS (1000u)
#define US_PER_S (1000000.0)
#define ECU_CATCHUP_PERIODS (5u) /* a late loop replays up to this many periods, then skips */
/* Frames taken from the bus right before a period's step, at most: a flood cannot delay the step
 * by more than this many frames' work; what is left is received after it, as before. */
#define ECU_RX_BEFORE_STEP_MAX (64u)

_Static_assert((LAP_E2E_CYCLE_MS_VEHICLE_DYNAMICS % ECU_PERIOD_MS) == 0u, "TX cycle not a multiple");
_Static_assert((LAP_E2E_CYCLE_MS_EGO_POSE % ECU_PERIOD_MS) == 0u, "TX cycle not a multiple");
_Static_assert((LAP_E2E_CYCLE_MS_ECU_STATUS % ECU_PERIOD_MS) == 0u, "TX cycle not a multiple");
_Static_assert((LAP_E2E_CYCLE_MS_ECU_DIAG % ECU_PERIOD_MS) == 0u, "TX cycle not a multiple");

#define STATE_INIT ((uint8_t)LAP_VEHICLE_ECU_STATUS_STATE_INIT_CHOICE)
#define STATE_STANDBY ((uint8_t)LAP_VEHICLE_ECU_STATUS_STATE_STANDBY_CHOICE)
#define STATE_ENGAGED ((uint8_t)LAP_VEHICLE_ECU_STATUS_STATE_ENGAGED_CHOICE)
#define STATE_SAFE_STOP ((uint8_t)LAP_VEHICLE_ECU_STATUS_STATE_SAFE_STOP_CHOICE)
#define STATE_FAULT ((uint8_t)LAP_VEHICLE_ECU_STATUS_STATE_FAULT_CHOICE)

#define REASON_NONE ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_NONE_CHOICE)
#define REASON_ENGAGE ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_ENGAGE_REQUESTED_CHOICE)
#define REASON_TIMEOUT ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_COMMAND_TIMEOUT_CHOICE)
#define REASON_E2E ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_E2_E_FAULT_CHOICE)
#define REASON_HEARTBEAT ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_HEARTBEAT_LOSS_CHOICE)
#define REASON_IMPLAUSIBLE ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_IMPLAUSIBLE_COMMAND_CHOICE)
#define REASON_DISENGAGE ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_DISENGAGE_REQUESTED_CHOICE)
#define REASON_PLANNER_STOP ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_PLANNER_SAFE_STOP_CHOICE)
#define REASON_STOPPED ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_STOPPED_CHOICE)
#define REASON_CONFLICT ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_SEQUENCE_CONFLICT_CHOICE)
#define REASON_RESUMED ((uint8_t)LAP_VEHICLE_ECU_STATUS_REASON_RESUMED_CHOICE)

#define MODE_OFF ((uint8_t)LAP_VEHICLE_PLANNER_COMMAND_MODE_OFF_CHOICE)
#define MODE_DRIVE ((uint8_t)LAP_VEHICLE_PLANNER_COMMAND_MODE_DRIVE_CHOICE)
#define MODE_SAFE_STOP ((uint8_t)LAP_VEHICLE_PLANNER_COMMAND_MODE_SAFE_STOP_CHOICE)
#define MODE_HOLD ((uint8_t)LAP_VEHICLE_PLANNER_COMMAND_MODE_HOLD_CHOICE)

#define PLANNER_STANDBY ((uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_STANDBY_CHOICE)
#define PLANNER_ACTIVE ((uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_ACTIVE_CHOICE)
#define PLANNER_DEGRADED ((uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_DEGRADED_CHOICE)
#define PLANNER_SAFE_STOP ((uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_SAFE_STOP_CHOICE)
#define PLANNER_FAULT ((uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_FAULT_CHOICE)

/* Messages the ECU publishes; index = position in tx_counter. */
enum { TX_VEHICLE_STATE = 0, TX_VEHICLE_DYNAMICS, TX_EGO_POSE, TX_ECU_STATUS, TX_ECU_DIAG };

typedef struct {
    uint32_t frame_id;
    uint16_t data_id;
    uint32_t period_cycles; /* control periods between two frames */
} tx_msg_t;

static const tx_msg_t TX_TABLE[] = {
    {LAP_VEHICLE_VEHICLE_STATE_FRAME_ID, LAP_E2E_DATA_ID_VEHICLE_STATE,
     LAP_E2E_CYCLE_MS_VEHICLE_STATE / ECU_PERIOD_MS},
    {LAP_VEHICLE_VEHICLE_DYNAMICS_FRAME_ID, LAP_E2E_DATA_ID_VEHICLE_DYNAMICS,
     LAP_E2E_CYCLE_MS_VEHICLE_DYNAMICS / ECU_PERIOD_MS},
    {LAP_VEHICLE_EGO_POSE_FRAME_ID, LAP_E2E_DATA_ID_EGO_POSE, LAP_E2E_CYCLE_MS_EGO_POSE / ECU_PERIOD_MS},
    {LAP_VEHICLE_ECU_STATUS_FRAME_ID, LAP_E2E_DATA_ID_ECU_STATUS, LAP_E2E_CYCLE_MS_ECU_STATUS / ECU_PERIOD_MS},
    {LAP_VEHICLE_ECU_DIAG_FRAME_ID, LAP_E2E_DATA_ID_ECU_DIAG, LAP_E2E_CYCLE_MS_ECU_DIAG / ECU_PERIOD_MS},
};
_Static_assert((sizeof(TX_TABLE) / sizeof(TX_TABLE[0])) == ECU_TX_MESSAGES, "TX table size");

static const uint32_t DBC_FRAME_IDS[] = LAP_DBC_FRAME_IDS;

/* ---------------------------------------------------------------- small helpers */

static void sat_inc(uint32_t *count)
{
    if (*count < UINT32_MAX) {
        (*count)++;
    }
}

static double clampd(double v, double lo, double hi)
{
    double r = v;
    if (r < lo) {
        r = lo;
    }
    if (r > hi) {
        r = hi;
    }
    return r;
}

static uint32_t rng_next(ecu_t *e)
{
    /* xorshift32: deterministic for a given seed, so fault-injection runs are reproducible. */
    uint32_t x = e->rng;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    e->rng = x;
    return x;
}

static bool rng_draw(ecu_t *e, double share)
{
    const double u = (double)rng_next(e) / 4294967296.0;
    return u < share;
}

static bool is_dbc_id(uint32_t id)
{
    bool found = false;
    for (uint32_t i = 0u; i < (uint32_t)(sizeof(DBC_FRAME_IDS) / sizeof(DBC_FRAME_IDS[0])); i++) {
        found = found || (DBC_FRAME_IDS[i] == id);
    }
    return found;
}

static bool faults_active(const ecu_t *e, uint64_t now_us)
{
    return ((double)(now_us - e->t_boot_us) / US_PER_S) >= e->cfg.fault_start_s;
}

/* ---------------------------------------------------------------- init */

static bool config_valid(const ecu_config_t *c)
{
    const ecu_limits_t *L = &ECU_LIMITS;
    bool ok = isfinite(c->x) && isfinite(c->y) && isfinite(c->heading) && isfinite(c->speed) &&
              isfinite(c->curvature);
    ok = ok && (fabs(c->x) <= L->init_position_max) && (fabs(c->y) <= L->init_position_max);
    ok = ok && (c->speed >= 0.0) && (c->speed <= L->init_speed_max);
    ok = ok && (fabs(c->curvature) <= L->init_curvature_max);
    ok = ok && (c->tx_drop_share >= 0.0) && (c->tx_drop_share <= 1.0);
    ok = ok && (c->tx_corrupt_share >= 0.0) && (c->tx_corrupt_share <= 1.0);
    ok = ok && (c->tx_delay_s >= 0.0) && (c->tx_delay_s <= L->tx_delay_max_s);
    ok = ok && (c->fault_start_s >= 0.0) && isfinite(c->fault_start_s);
    return ok;
}

static void stream_init(ecu_stream_t *s, uint16_t data_id, uint8_t max_delta, uint32_t cycle_ms)
{
    e2e_rx_init(&s->e2e, data_id, max_delta);
    s->timeout_us = (uint64_t)ECU_LIMITS.timeout_cycles * cycle_ms * US_PER_MS;
    s->t_applied_us = 0u;
    s->ok_streak = 0u;
    s->clean_frames = 0u;
    s->errors = 0u;
    s->conflicts = 0u;
    s->valid = false;
    s->fresh = false;
}

void ecu_init(ecu_t *e, const ecu_config_t *cfg, const hal_t *hal)
{
    const ecu_counters_t zero = {0};
    e->hal = hal;
    e->cfg = *cfg;
    e->config_ok = config_valid(cfg);
    if (!e->config_ok) {
        /* A FAULT must stay visible on the bus: no injected TX faults on a rejected config. */
        e->cfg.tx_drop_share = 0.0;
        e->cfg.tx_corrupt_share = 0.0;
        e->cfg.tx_delay_s = 0.0;
        e->cfg.tx_freeze_counter = 0u;
        e->cfg.tx_silent = 0u;
    }
    e->state = STATE_INIT;
    e->reason = REASON_NONE;
    e->planner_state = (uint8_t)LAP_VEHICLE_PLANNER_STATUS_STATE_INIT_CHOICE;
    e->implausible_pending = false;
    e->e2e_fault_pending = false;
    e->engagement_resumes = 0u;
    e->t_safe_stop_us = 0u;
    e->period_us = (uint64_t)ECU_PERIOD_MS * US_PER_MS;
    e->t_boot_us = hal->now_us(hal->ctx);
    e->t_now_us = e->t_boot_us;
    e->next_deadline_us = e->t_boot_us;
    stream_init(&e->cmd_rx, LAP_E2E_DATA_ID_PLANNER_COMMAND, LAP_E2E_MAX_DELTA_PLANNER_COMMAND,
                LAP_E2E_CYCLE_MS_PLANNER_COMMAND);
    stream_init(&e->hb_rx, LAP_E2E_DATA_ID_PLANNER_STATUS, LAP_E2E_MAX_DELTA_PLANNER_STATUS,
                LAP_E2E_CYCLE_MS_PLANNER_STATUS);
    stream_init(&e->path_rx, LAP_E2E_DATA_ID_PLANNER_PATH, LAP_E2E_MAX_DELTA_PLANNER_PATH,
                LAP_E2E_CYCLE_MS_PLANNER_PATH);
    e->path.valid = false;
    e->path.knots = 0u;
    e->stop_path.valid = false;
    e->stop_path.knots = 0u;
    e->odometer = 0.0;
    e->cmd.engage_request = false;
    e->cmd.mode = MODE_OFF;
    e->cmd.accel = 0.0;
    e->cmd.curvature = 0.0;
    e->accel_request = 0.0;
    /* A scenario can start the vehicle in a curve: its steering then holds that curvature in
     * STANDBY, as it holds the speed, until the planner engages. */
    e->curvature_request = e->config_ok ? cfg->curvature : 0.0;
    const double dt = (double)e->period_us / US_PER_S;
    if (e->config_ok) {
        plant_init(&e->plant, dt, cfg->x, cfg->y, cfg->heading, cfg->speed, cfg->curvature);
    } else {
        plant_init(&e->plant, dt, 0.0, 0.0, 0.0, 0.0, 0.0);
    }
    e->n = zero;
    for (uint32_t i = 0u; i < ECU_TX_MESSAGES; i++) {
        e->tx_counter[i] = 0u;
    }
    e->rng = (cfg->seed != 0u) ? cfg->seed : 0x2545F491u; /* xorshift must not start at 0 */
    e->tx_head = 0u;
    e->tx_count = 0u;
}

/* ---------------------------------------------------------------- receive */

/* E2E bookkeeping shared by the planner streams. Returns true when the frame may be applied.
 * escalate: a saturated error count is an E2E fault (command and heartbeat); the path stream's
 * errors only make its path unusable, since the vehicle needs no path while the planner drives. */
static bool stream_check(ecu_t *e, ecu_stream_t *s, const hal_frame_t *f, bool escalate)
{
    bool conflict = false;
    const e2e_status_t st = e2e_rx_check(&s->e2e, f->data, f->dlc, &conflict);
    const bool usable = (st == E2E_STATUS_OK) || (st == E2E_STATUS_OK_SOME_LOST);
    switch (st) {
    case E2E_STATUS_BAD_CRC:
        sat_inc(&e->n.bad_crc);
        break;
    case E2E_STATUS_BAD_LENGTH:
        sat_inc(&e->n.bad_length);
        break;
    case E2E_STATUS_REPEATED:
        sat_inc(&e->n.repeated);
        break;
    case E2E_STATUS_WRONG_SEQUENCE:
        sat_inc(&e->n.wrong_sequence);
        break;
    default:
        break;
    }
    if (usable) {
        /* A clean frame pays back one error (panda-style leaky count). */
        s->errors = (s->errors > 0u) ? (uint8_t)(s->errors - 1u) : 0u;
    } else {
        s->errors = (s->errors < ECU_LIMITS.e2e_error_max) ? (uint8_t)(s->errors + 1u) : s->errors;
        s->ok_streak = 0u;
        if (escalate && (s->errors >= ECU_LIMITS.e2e_error_max)) {
            /* Latched for the next step: a good frame right after must not hide it. */
            e->e2e_fault_pending = true;
        }
    }
    if (conflict) {
        sat_inc(&e->n.conflict_events);
        s->conflicts = (s->conflicts < ECU_LIMITS.conflict_max) ? (uint8_t)(s->conflicts + 1u) : s->conflicts;
        s->clean_frames = 0u;
    } else if (usable) {
        s->clean_frames++;
        if ((s->clean_frames >= ECU_LIMITS.conflict_decay_frames) && (s->conflicts > 0u)) {
            s->conflicts--;
            s->clean_frames = 0u;
        }
    } else {
        /* neither clean nor conflicting: no change to the conflict evidence */
    }
    return usable;
}

static void stream_applied(ecu_t *e, ecu_stream_t *s, uint64_t now_us)
{
    sat_inc(&e->n.rx_ok);
    s->t_applied_us = now_us;
    s->valid = true;
    s->fresh = true;
    if (s->ok_streak < UINT32_MAX) {
        s->ok_streak++;
    }
}

static void rx_command(ecu_t *e, const hal_frame_t *f, uint64_t now_us)
{
    if (stream_check(e, &e->cmd_rx, f, true)) {
        struct lap_vehicle_planner_command_t m;
        (void)lap_vehicle_planner_command_unpack(&m, f->data, f->dlc);
        /* E2E proves the frame is intact, not that its contents make sense. */
        const bool plausible = lap_vehicle_planner_command_target_accel_is_in_range(m.target_accel) &&
                               lap_vehicle_planner_command_target_curvature_is_in_range(m.target_curvature) &&
                               lap_vehicle_planner_command_target_speed_is_in_range(m.target_speed) &&
                               (m.mode <= MODE_HOLD);
        if (plausible) {
            e->cmd.engage_request = (m.engage_request != 0u);
            e->cmd.mode = m.mode;
            e->cmd.accel = lap_vehicle_planner_command_target_accel_decode(m.target_accel);
            e->cmd.curvature = lap_vehicle_planner_command_target_curvature_decode(m.target_curvature);
            stream_applied(e, &e->cmd_rx, now_us);
        } else {
            sat_inc(&e->n.implausible);
            e->cmd_rx.ok_streak = 0u;
            e->implausible_pending = true;
        }
    }
}

static void rx_heartbeat(ecu_t *e, const hal_frame_t *f, uint64_t now_us)
{
    if (stream_check(e, &e->hb_rx, f, true)) {
        struct lap_vehicle_planner_status_t m;
        (void)lap_vehicle_planner_status_unpack(&m, f->data, f->dlc);
        if (m.state <= PLANNER_FAULT) {
            e->planner_state = m.state;
            stream_applied(e, &e->hb_rx, now_us);
        } else {
            /* An undefined planner state is not a heartbeat: it does not refresh the stream. */
            sat_inc(&e->n.implausible);
            e->hb_rx.ok_streak = 0u;
        }
    }
}

/* The planner's path: segment i runs from KNOT_SPACING x (i-1) to KNOT_SPACING x i metres ahead of
 * where the vehicle was when the frame was sent, and CURVATURE_i is its mean curvature there, i.e.
 * its heading change over the segment. Stored as the heading the path has at each knot, from the
 * vehicle's own heading and odometer at arrival (the few centimetres driven since it was sent are
 * within the signal's resolution). KNOT_SPACING 0 says the planner has no path: hold. */
static void rx_path(ecu_t *e, const hal_frame_t *f, uint64_t now_us)
{
    if (stream_check(e, &e->path_rx, f, false)) {
        struct lap_vehicle_planner_path_t m;
        (void)lap_vehicle_planner_path_unpack(&m, f->data, f->dlc);
        const int16_t raw[ECU_PATH_KNOTS] = {m.curvature_1, m.curvature_2, m.curvature_3, m.curvature_4};
        bool plausible = lap_vehicle_planner_path_knot_spacing_is_in_range(m.knot_spacing);
        for (uint32_t i = 0u; i < ECU_PATH_KNOTS; i++) {
            plausible = plausible && lap_vehicle_planner_path_curvature_1_is_in_range(raw[i]);
        }
        if (plausible) {
            const double spacing = lap_vehicle_planner_path_knot_spacing_decode(m.knot_spacing);
            double heading = e->plant.heading;
            double kappa = 0.0;
            for (uint32_t i = 0u; i < ECU_PATH_KNOTS; i++) {
                kappa = lap_vehicle_planner_path_curvature_1_decode(raw[i]);
                heading += kappa * spacing;
                e->path.s[i] = e->odometer + ((double)i + 1.0) * spacing;
                e->path.heading[i] = heading;
            }
            e->path.kappa_end = kappa;
            e->path.knots = (uint8_t)ECU_PATH_KNOTS;
            e->path.valid = spacing > 0.0;
            stream_applied(e, &e->path_rx, now_us);
        } else {
            /* Not a command: no stop for it, but no path from it either. */
            sat_inc(&e->n.implausible);
            e->path.valid = false;
            e->path_rx.ok_streak = 0u;
        }
    }
}

void ecu_rx(ecu_t *e, const hal_frame_t *frame, uint64_t now_us)
{
    hal_frame_t f = *frame;
    if (f.dlc > HAL_FRAME_MAX_DLC) {
        f.dlc = HAL_FRAME_MAX_DLC + 1u; /* keep it a length error without reading past data[] */
    }
    if ((f.flags & (HAL_FRAME_FLAG_EXTENDED | HAL_FRAME_FLAG_RTR | HAL_FRAME_FLAG_ERROR)) != 0u) {
        sat_inc(&e->n.unknown_id); /* the contract has only 11-bit data frames */
    } else if (f.id == LAP_VEHICLE_PLANNER_COMMAND_FRAME_ID) {
        rx_command(e, &f, now_us);
    } else if (f.id == LAP_VEHICLE_PLANNER_STATUS_FRAME_ID) {
        rx_heartbeat(e, &f, now_us);
    } else if (f.id == LAP_VEHICLE_PLANNER_PATH_FRAME_ID) {
        rx_path(e, &f, now_us);
    } else if (is_dbc_id(f.id)) {
        sat_inc(&e->n.foreign_id);
    } else {
        sat_inc(&e->n.unknown_id);
    }
}

/* ---------------------------------------------------------------- supervision and decisions */

static void stream_supervise(ecu_t *e, ecu_stream_t *s, uint64_t now_us)
{
    const bool fresh = s->valid && ((now_us - s->t_applied_us) < s->timeout_us);
    if (s->fresh && !fresh) {
        sat_inc(&e->n.timeouts);
    }
    s->fresh = fresh;
    if (!fresh) {
        s->ok_streak = 0u;
    }
}

/* The planner asks for control: a fresh command with the request bit and a driving mode. */
static bool request_active(const ecu_t *e)
{
    return e->cmd_rx.fresh && e->cmd.engage_request && ((e->cmd.mode == MODE_DRIVE) || (e->cmd.mode == MODE_HOLD));
}

static bool planner_ready(const ecu_t *e)
{
    return e->hb_rx.fresh && ((e->planner_state == PLANNER_STANDBY) || (e->planner_state == PLANNER_ACTIVE) ||
                              (e->planner_state == PLANNER_DEGRADED));
}

static bool engage_allowed(const ecu_t *e)
{
    return request_active(e) && planner_ready(e) && !e->implausible_pending && !e->e2e_fault_pending &&
           (e->cmd_rx.ok_streak >= ECU_LIMITS.engage_min_ok_frames) && (e->cmd_rx.errors == 0u) &&
           (e->hb_rx.errors == 0u) && (e->cmd_rx.conflicts == 0u) && (e->hb_rx.conflicts == 0u);
}

/* Why control must be given up now, in priority order; REASON_NONE when it may continue. */
static uint8_t engaged_fault(const ecu_t *e)
{
    uint8_t reason = REASON_NONE;
    if ((e->cmd_rx.conflicts >= ECU_LIMITS.conflict_max) || (e->hb_rx.conflicts >= ECU_LIMITS.conflict_max)) {
        reason = REASON_CONFLICT;
    } else if (e->e2e_fault_pending) {
        reason = REASON_E2E;
    } else if (e->implausible_pending) {
        reason = REASON_IMPLAUSIBLE;
    } else if (!e->cmd_rx.fresh) {
        reason = REASON_TIMEOUT;
    } else if (!e->hb_rx.fresh) {
        reason = REASON_HEARTBEAT;
    } else if ((e->cmd.mode == MODE_SAFE_STOP) || (e->planner_state == PLANNER_SAFE_STOP) ||
               (e->planner_state == PLANNER_FAULT)) {
        reason = REASON_PLANNER_STOP;
    } else if (!request_active(e)) {
        reason = REASON_DISENGAGE;
    } else {
        reason = REASON_NONE;
    }
    return reason;
}

static bool standstill(const ecu_t *e)
{
    /* The plant clamps to exactly zero when braking through it (no reverse). */
    return e->plant.speed <= 0.0;
}

/* A safe stop caused only by a gap in the command stream may hand control back, as the AUTOSAR
 * E2E state machine returns from INVALID to VALID after enough OK frames: a burst of lost frames
 * looks exactly like a dead planner for the first 3 periods, so the ECU must start braking, but
 * once the same planner's stream has re-qualified (every engage condition again, including 5
 * consecutive clean frames) the vehicle need not be stopped. Bounded in time (the braking done
 * meanwhile is small) and in count (repeated gaps are a link fault); any other reason latches. */
static bool resume_allowed(const ecu_t *e)
{
    const uint64_t window_us = (uint64_t)(ECU_LIMITS.resume_window_s * 1e6);
    return (e->reason == REASON_TIMEOUT) && !standstill(e) &&
           (e->engagement_resumes < ECU_LIMITS.resume_max) &&
           ((e->t_now_us - e->t_safe_stop_us) <= window_us) && engage_allowed(e);
}

/* A path with knots, applied within its stream's timeout (3 cycles), on a clean stream. */
static bool path_usable(const ecu_t *e)
{
    const ecu_stream_t *s = &e->path_rx;
    const bool fresh = s->valid && ((e->t_now_us - s->t_applied_us) < s->timeout_us);
    return e->path.valid && fresh && (s->errors == 0u) && (s->conflicts == 0u);
}

/* On entering SAFE_STOP: whether the stop steers along the planner's last path, and from where.
 * Only where the planner fell silent or asked for the stop itself, and only a path that arrived
 * within its timeout on a clean stream. Where a second sender, a corrupt link or an implausible
 * command caused the stop, the path may be the liar's, and holding the curvature is the action
 * that is safe whoever lies (docs/ecu.md). Knots already passed need no dropping: the stop aims
 * only at knots ahead of it (stop_path_curvature). */
static void latch_stop_path(ecu_t *e, uint8_t reason)
{
    const bool planner_silent_or_stopping =
        (reason == REASON_TIMEOUT) || (reason == REASON_HEARTBEAT) || (reason == REASON_PLANNER_STOP);
    e->stop_path.valid = false;
    if (planner_silent_or_stopping && path_usable(e)) {
        e->stop_path = e->path;
        sat_inc(&e->n.path_stops);
    }
}

static void decide(ecu_t *e)
{
    switch (e->state) {
    case STATE_INIT:
        e->state = e->config_ok ? STATE_STANDBY : STATE_FAULT;
        e->reason = REASON_NONE;
        break;
    case STATE_STANDBY:
        if (engage_allowed(e)) {
            e->state = STATE_ENGAGED;
            e->reason = REASON_ENGAGE;
            e->engagement_resumes = 0u;
        }
        break;
    case STATE_ENGAGED: {
        const uint8_t reason = engaged_fault(e);
        if (reason != REASON_NONE) {
            e->state = STATE_SAFE_STOP;
            e->reason = reason; /* latched until STANDBY, or until RESUMED (resume_allowed) */
            e->t_safe_stop_us = e->t_now_us;
            latch_stop_path(e, reason);
        }
        break;
    }
    case STATE_SAFE_STOP:
        if (resume_allowed(e)) {
            e->state = STATE_ENGAGED;
            e->reason = REASON_RESUMED;
            e->engagement_resumes++;
            sat_inc(&e->n.resumes);
            e->stop_path.valid = false;
        } else if (standstill(e) && !request_active(e)) {
            e->state = STATE_STANDBY;
            e->reason = REASON_STOPPED;
            e->stop_path.valid = false;
        }
        break;
    default:
        /* FAULT is latched: a start-up configuration error needs a restart. */
        e->state = STATE_FAULT;
        break;
    }
}

/* ---------------------------------------------------------------- actuation */

static double rate_limit(double previous, double target, double max_step, uint32_t *clamps)
{
    const double out = clampd(target, previous - max_step, previous + max_step);
    if (out != target) {
        sat_inc(clamps);
    }
    return out;
}

/* The ECU's own command limiter (order as in Autoware's vehicle_cmd_gate: longitudinal range then
 * rate; lateral absolute and lateral-acceleration bound, then rate, then the bound once more so
 * that a bound shrinking with rising speed is never exceeded). */
static void apply_limits(ecu_t *e, double accel_target, double curvature_target)
{
    const ecu_limits_t *L = &ECU_LIMITS;
    const double dt = e->plant.dt;
    const double v = e->plant.speed;

    double a = clampd(accel_target, L->accel_min, L->accel_max);
    if (a != accel_target) {
        sat_inc(&e->n.accel_clamps);
    }
    e->accel_request = rate_limit(e->accel_request, a, L->jerk_max * dt, &e->n.jerk_clamps);

    const double k_max = limits_curve_eval(&L->curvature_max, v);
    double bound = k_max;
    double k = clampd(curvature_target, -k_max, k_max);
    if (k != curvature_target) {
        sat_inc(&e->n.curvature_clamps);
    }
    bool lat_bound = false;
    if (v > L->lat_speed_floor) {
        const double k_lat = L->lat_accel_max / (v * v);
        if (fabs(k) > k_lat) {
            k = (k > 0.0) ? k_lat : -k_lat;
            sat_inc(&e->n.lat_accel_clamps);
        }
        if (k_lat < bound) {
            bound = k_lat;
            lat_bound = true;
        }
    }
    const double rate = limits_curve_eval(&L->curvature_rate_max, v);
    double k_out = rate_limit(e->curvature_request, k, rate * dt, &e->n.curvature_rate_clamps);
    if (fabs(k_out) > bound) {
        k_out = (k_out > 0.0) ? bound : -bound;
        sat_inc(lat_bound ? &e->n.lat_accel_clamps : &e->n.curvature_clamps);
    }
    e->curvature_request = k_out;
}

/* [1/m] the curvature that brings the vehicle to the heading the stop's path has at its next
 * knot, by the time it gets there: heading error over the distance left. Aiming at headings, not
 * replaying curvatures, also takes out what the steering lag and the metres driven between the
 * path's sending and the stop would otherwise leave as a heading error. A knot nearer than
 * PATH_AIM_MIN_M counts as passed (an error over a vanishing distance is no curvature); past the
 * last knot the path's last curvature holds. */
#define PATH_AIM_MIN_M (1.0)

static double stop_path_curvature(const ecu_t *e)
{
    const ecu_path_t *p = &e->stop_path;
    double kappa = p->kappa_end;
    bool found = false;
    for (uint32_t i = 0u; (i < p->knots) && !found; i++) {
        const double ahead = p->s[i] - e->odometer;
        if (ahead > PATH_AIM_MIN_M) {
            kappa = plant_wrap_angle(p->heading[i] - e->plant.heading) / ahead;
            found = true;
        }
    }
    return kappa;
}

/* Steer the safe stop along its latched path, within the ECU's own lateral limits (curvature and
 * lateral acceleration at this speed, then the curvature rate). Not counted as clamps: they are
 * not limits applied to a planner command. */
static void steer_along_stop_path(ecu_t *e)
{
    const ecu_limits_t *L = &ECU_LIMITS;
    const double v = e->plant.speed;
    double k_max = limits_curve_eval(&L->curvature_max, v);
    if (v >= L->lat_speed_floor) {
        const double k_lat = L->lat_accel_max / (v * v);
        k_max = (k_lat < k_max) ? k_lat : k_max;
    }
    const double k = clampd(stop_path_curvature(e), -k_max, k_max);
    uint32_t ignored = 0u;
    const double rate = limits_curve_eval(&L->curvature_rate_max, v);
    e->curvature_request = rate_limit(e->curvature_request, k, rate * e->plant.dt, &ignored);
}

/* Jerk-limited stop towards safe_stop_decel, releasing the brake on a predicted speed so the
 * deceleration has faded out by standstill. The curvature follows the stop's latched path where
 * it has one (latch_stop_path), and is held otherwise. */
static void safe_stop(ecu_t *e)
{
    const ecu_limits_t *L = &ECU_LIMITS;
    double v_pred = e->plant.speed + e->plant.accel * L->safe_stop_horizon;
    if (v_pred < 0.0) {
        v_pred = 0.0;
    }
    double target = -sqrt(2.0 * L->safe_stop_jerk * v_pred);
    if (target < L->safe_stop_decel) {
        target = L->safe_stop_decel;
    }
    if ((e->plant.speed > 0.0) && (target > -L->safe_stop_creep_decel)) {
        target = -L->safe_stop_creep_decel; /* never leave the vehicle creeping */
    }
    uint32_t ignored = 0u; /* the safe stop's own rate limit is not a clamp of a planner command */
    e->accel_request = rate_limit(e->accel_request, target, L->safe_stop_jerk * e->plant.dt, &ignored);
    if ((e->state == STATE_SAFE_STOP) && e->stop_path.valid) {
        steer_along_stop_path(e);
    }
}

static void actuate(ecu_t *e)
{
    switch (e->state) {
    case STATE_ENGAGED: {
        double a = e->cmd.accel;
        if ((e->cmd.mode == MODE_HOLD) && (a > 0.0)) {
            a = 0.0; /* HOLD: the planner may brake or hold, never accelerate */
        }
        apply_limits(e, a, e->cmd.curvature);
        break;
    }
    case STATE_SAFE_STOP:
    case STATE_FAULT:
        safe_stop(e);
        break;
    default:
        /* STANDBY/INIT: no planner authority; hold speed and curvature like a driver would. */
        e->accel_request = 0.0;
        break;
    }
    plant_step(&e->plant, e->accel_request, e->curvature_request);
    e->odometer += e->plant.speed * e->plant.dt; /* [m] never negative: the plant does not reverse */
}

/* ---------------------------------------------------------------- transmit */

static void tx_hal_send(ecu_t *e, const hal_frame_t *f)
{
    if (e->hal->send(e->hal->ctx, f) == HAL_OK) {
        sat_inc(&e->n.tx_frames);
    } else {
        sat_inc(&e->n.tx_errors);
    }
}

static void tx_flush(ecu_t *e, uint64_t now_us)
{
    while ((e->tx_count > 0u) && (e->tx_line[e->tx_head].due_us <= now_us)) {
        tx_hal_send(e, &e->tx_line[e->tx_head].frame);
        e->tx_head = (e->tx_head + 1u) % ECU_TX_DELAY_SLOTS;
        e->tx_count--;
    }
}

static void tx_queue(ecu_t *e, const hal_frame_t *f, uint64_t due_us)
{
    if (e->tx_count < ECU_TX_DELAY_SLOTS) {
        const uint32_t slot = (e->tx_head + e->tx_count) % ECU_TX_DELAY_SLOTS;
        e->tx_line[slot].frame = *f;
        e->tx_line[slot].due_us = due_us;
        e->tx_count++;
    } else {
        sat_inc(&e->n.tx_overflow);
    }
}

/* Encode a physical value into a signal after clamping it into the signal's DBC range (the
 * generated encoder would otherwise overflow its integer type). Scale and range come from the
 * generated code only. */
#define ENC(MSG, SIG, msg, sig, value)                                                              \
    lap_vehicle_##msg##_##sig##_encode(clampd((value), lap_vehicle_##msg##_##sig##_decode(LAP_RAW_MIN_##MSG##_##SIG), \
                                              lap_vehicle_##msg##_##sig##_decode(LAP_RAW_MAX_##MSG##_##SIG)))
#define REPORT(MSG, SIG, count) ((count) < (uint32_t)LAP_RAW_MAX_##MSG##_##SIG ? (count) : (uint32_t)LAP_RAW_MAX_##MSG##_##SIG)

static void pack_payload(const ecu_t *e, uint32_t msg, uint8_t *d)
{
    const plant_t *p = &e->plant;
    const ecu_counters_t *n = &e->n;
    switch (msg) {
    case TX_VEHICLE_STATE: {
        struct lap_vehicle_vehicle_state_t m;
        (void)lap_vehicle_vehicle_state_init(&m);
        m.engaged = (e->state == STATE_ENGAGED) ? 1u : 0u;
        m.standstill = standstill(e) ? 1u : 0u;
        m.fault = ((e->state == STATE_SAFE_STOP) || (e->state == STATE_FAULT)) ? 1u : 0u;
        m.speed = ENC(VEHICLE_STATE, SPEED, vehicle_state, speed, p->speed);
        m.accel = ENC(VEHICLE_STATE, ACCEL, vehicle_state, accel, p->accel);
        m.curvature = ENC(VEHICLE_STATE, CURVATURE, vehicle_state, curvature, p->curvature);
        (void)lap_vehicle_vehicle_state_pack(d, &m, E2E_FRAME_LEN);
        break;
    }
    case TX_VEHICLE_DYNAMICS: {
        struct lap_vehicle_vehicle_dynamics_t m;
        (void)lap_vehicle_vehicle_dynamics_init(&m);
        m.yaw_rate = ENC(VEHICLE_DYNAMICS, YAW_RATE, vehicle_dynamics, yaw_rate, plant_yaw_rate(p));
        m.lat_accel = ENC(VEHICLE_DYNAMICS, LAT_ACCEL, vehicle_dynamics, lat_accel, plant_lat_accel(p));
        m.steer_angle = ENC(VEHICLE_DYNAMICS, STEER_ANGLE, vehicle_dynamics, steer_angle, plant_steer_angle(p));
        (void)lap_vehicle_vehicle_dynamics_pack(d, &m, E2E_FRAME_LEN);
        break;
    }
    case TX_EGO_POSE: {
        struct lap_vehicle_ego_pose_t m;
        (void)lap_vehicle_ego_pose_init(&m);
        m.x = ENC(EGO_POSE, X, ego_pose, x, p->x);
        m.y = ENC(EGO_POSE, Y, ego_pose, y, p->y);
        m.heading = ENC(EGO_POSE, HEADING, ego_pose, heading, p->heading);
        (void)lap_vehicle_ego_pose_pack(d, &m, E2E_FRAME_LEN);
        break;
    }
    case TX_ECU_STATUS: {
        struct lap_vehicle_ecu_status_t m;
        (void)lap_vehicle_ecu_status_init(&m);
        m.state = e->state;
        m.reason = e->reason;
        m.accel_clamps = (uint8_t)REPORT(ECU_STATUS, ACCEL_CLAMPS, n->accel_clamps);
        m.jerk_clamps = (uint8_t)REPORT(ECU_STATUS, JERK_CLAMPS, n->jerk_clamps);
        m.curvature_clamps = (uint8_t)REPORT(ECU_STATUS, CURVATURE_CLAMPS, n->curvature_clamps);
        m.curvature_rate_clamps = (uint8_t)REPORT(ECU_STATUS, CURVATURE_RATE_CLAMPS, n->curvature_rate_clamps);
        m.lat_accel_clamps = (uint8_t)REPORT(ECU_STATUS, LAT_ACCEL_CLAMPS, n->lat_accel_clamps);
        (void)lap_vehicle_ecu_status_pack(d, &m, E2E_FRAME_LEN);
        break;
    }
    default: {
        struct lap_vehicle_ecu_diag_t m;
        const uint32_t sequence = (n->repeated > (UINT32_MAX - n->wrong_sequence)) ? UINT32_MAX
                                                                                   : (n->repeated + n->wrong_sequence);
        (void)lap_vehicle_ecu_diag_init(&m);
        m.bad_crc_count = (uint16_t)REPORT(ECU_DIAG, BAD_CRC_COUNT, n->bad_crc);
        m.sequence_error_count = (uint16_t)REPORT(ECU_DIAG, SEQUENCE_ERROR_COUNT, sequence);
        m.bad_length_count = (uint8_t)REPORT(ECU_DIAG, BAD_LENGTH_COUNT, n->bad_length);
        m.unknown_id_count = (uint16_t)REPORT(ECU_DIAG, UNKNOWN_ID_COUNT, n->unknown_id);
        m.timeout_count = (uint8_t)REPORT(ECU_DIAG, TIMEOUT_COUNT, n->timeouts);
        (void)lap_vehicle_ecu_diag_pack(d, &m, E2E_FRAME_LEN);
        break;
    }
    }
}

/* Pack, protect and hand one message to the fault injector / delay line. */
static void tx_message(ecu_t *e, uint32_t msg, uint64_t now_us)
{
    const tx_msg_t *t = &TX_TABLE[msg];
    const bool faulty = faults_active(e, now_us);
    hal_frame_t f;
    f.id = t->frame_id;
    f.dlc = E2E_FRAME_LEN;
    f.flags = 0u;
    for (uint32_t i = 0u; i < E2E_FRAME_LEN; i++) {
        f.data[i] = 0u;
    }
    pack_payload(e, msg, f.data);
    if (!(faulty && (e->cfg.tx_freeze_counter != 0u))) {
        e->tx_counter[msg] = (uint8_t)((e->tx_counter[msg] + 1u) % E2E_COUNTER_MOD);
    }
    e2e_protect(f.data, t->data_id, e->tx_counter[msg]);
    if (faulty && (e->cfg.tx_corrupt_share > 0.0) && rng_draw(e, e->cfg.tx_corrupt_share)) {
        f.data[0] = (uint8_t)(f.data[0] ^ 0xFFu); /* any non-zero flip makes the CRC wrong */
    }
    if (faulty && (e->cfg.tx_silent != 0u)) {
        sat_inc(&e->n.tx_dropped);
    } else if (faulty && (e->cfg.tx_drop_share > 0.0) && rng_draw(e, e->cfg.tx_drop_share)) {
        sat_inc(&e->n.tx_dropped);
    } else if (faulty && (e->cfg.tx_delay_s > 0.0)) {
        tx_queue(e, &f, now_us + (uint64_t)(e->cfg.tx_delay_s * US_PER_S));
    } else if (e->tx_count > 0u) {
        tx_queue(e, &f, now_us); /* keep order behind frames still in the delay line */
    } else {
        tx_hal_send(e, &f);
    }
}

/* ---------------------------------------------------------------- cycle and scheduler */

void ecu_step(ecu_t *e, uint64_t now_us)
{
    e->t_now_us = now_us;
    stream_supervise(e, &e->cmd_rx, now_us);
    stream_supervise(e, &e->hb_rx, now_us);
    decide(e);
    e->implausible_pending = false;
    e->e2e_fault_pending = false;
    actuate(e);
    for (uint32_t msg = 0u; msg < ECU_TX_MESSAGES; msg++) {
        if ((e->n.cycles % TX_TABLE[msg].period_cycles) == 0u) {
            tx_message(e, msg, now_us);
        }
    }
    tx_flush(e, now_us);
    sat_inc(&e->n.cycles);
}

int ecu_run_until(ecu_t *e, uint64_t t_end_us)
{
    int rc = HAL_OK;
    uint64_t now = e->hal->now_us(e->hal->ctx);
    while ((rc != HAL_ERROR) && (now < t_end_us)) {
        tx_flush(e, now);
        if (now >= e->next_deadline_us) {
            /* Whatever reached the bus before the deadline is received first, as a controller's
             * RX interrupt has already stored it when the periodic task runs. Otherwise a command
             * that arrives exactly at the deadline (always, in lock-step) counts one period late:
             * two lost 20 ms frames then looked like three, and timed out (docs/ecu.md). */
            hal_frame_t f;
            for (uint32_t n = 0u; n < ECU_RX_BEFORE_STEP_MAX; n++) {
                rc = e->hal->recv(e->hal->ctx, &f, 0u);
                if (rc != HAL_OK) {
                    break;
                }
                ecu_rx(e, &f, e->hal->now_us(e->hal->ctx));
            }
            if (rc == HAL_ERROR) {
                break;
            }
            rc = HAL_OK;
            now = e->hal->now_us(e->hal->ctx);
            ecu_step(e, now);
            e->next_deadline_us += e->period_us;
            /* Deadlines already past: next_deadline_us and `behind` more periods after it. */
            const uint64_t behind = (now >= e->next_deadline_us) ? ((now - e->next_deadline_us) / e->period_us) : 0u;
            if (behind >= ECU_CATCHUP_PERIODS) {
                /* Too far behind to replay: skip to the next future deadline, count what was lost. */
                const uint64_t skipped = behind + 1u;
                const uint64_t total = (uint64_t)e->n.overruns + skipped;
                e->n.overruns = (total < UINT32_MAX) ? (uint32_t)total : UINT32_MAX;
                e->next_deadline_us += skipped * e->period_us;
            }
        } else {
            uint64_t wake = (e->next_deadline_us < t_end_us) ? e->next_deadline_us : t_end_us;
            if ((e->tx_count > 0u) && (e->tx_line[e->tx_head].due_us < wake)) {
                wake = e->tx_line[e->tx_head].due_us;
            }
            const uint64_t wait = (wake > now) ? (wake - now) : 0u;
            hal_frame_t f;
            rc = e->hal->recv(e->hal->ctx, &f, (uint32_t)((wait < UINT32_MAX) ? wait : UINT32_MAX));
            if (rc == HAL_OK) {
                ecu_rx(e, &f, e->hal->now_us(e->hal->ctx));
            }
        }
        now = e->hal->now_us(e->hal->ctx);
    }
    return (rc == HAL_ERROR) ? HAL_ERROR : HAL_OK;
}

void ecu_get_snapshot(const ecu_t *e, ecu_snapshot_t *out)
{
    out->now_us = e->t_now_us;
    out->state = e->state;
    out->reason = e->reason;
    out->accel_request = e->accel_request;
    out->curvature_request = e->curvature_request;
    out->x = e->plant.x;
    out->y = e->plant.y;
    out->heading = e->plant.heading;
    out->speed = e->plant.speed;
    out->accel = e->plant.accel;
    out->curvature = e->plant.curvature;
    out->cmd_e2e_errors = e->cmd_rx.errors;
    out->hb_e2e_errors = e->hb_rx.errors;
    out->cmd_fresh = e->cmd_rx.fresh ? 1u : 0u;
    out->hb_fresh = e->hb_rx.fresh ? 1u : 0u;
    out->path_fresh = path_usable(e) ? 1u : 0u;
    out->stop_follows_path = ((e->state == STATE_SAFE_STOP) && e->stop_path.valid) ? 1u : 0u;
    out->odometer = e->odometer;
}

void ecu_get_counters(const ecu_t *e, ecu_counters_t *out)
{
    *out = e->n;
}

uint32_t ecu_sizeof(void)
{
    return (uint32_t)sizeof(ecu_t);
}

uint32_t ecu_config_sizeof(void)
{
    return (uint32_t)sizeof(ecu_config_t);
}

uint32_t ecu_snapshot_sizeof(void)
{
    return (uint32_t)sizeof(ecu_snapshot_t);
}

uint32_t ecu_counters_sizeof(void)
{
    return (uint32_t)sizeof(ecu_counters_t);
}
