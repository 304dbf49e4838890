/* ECU core: receive checks, safety state machine, command limits, safe stop, plant and the
 * E2E-protected status messages. Sees the outside world only through hal.h.
 *
 * Shape (one cycle = one call of the step): ecu_rx() parses and checks one frame and caches the
 * latest valid command and heartbeat; the cyclic step decides (state machine), limits, actuates
 * the plant and packs the outgoing frames. ecu_run_until() is the scheduler both the real-time
 * main loop and the lock-step/test drivers use. */
#ifndef ECU_H
#define ECU_H

#include <stdbool.h>
#include <stdint.h>

#include "e2e.h"
#include "hal.h"
#include "plant.h"

#define ECU_TX_DELAY_SLOTS (256u) /* frames the fault-injection delay line holds */
#define ECU_TX_MESSAGES (5u)
#define ECU_PATH_KNOTS (4u) /* PLANNER_PATH's curvature knots */

/* Start-up configuration. Integers instead of bool keep the layout trivial for ctypes. */
typedef struct {
    double x;                /* [m] initial map-frame position */
    double y;                /* [m] */
    double heading;          /* [rad] */
    double speed;            /* [m/s] initial speed (held in STANDBY, like a driver would) */
    double curvature;        /* [1/m] initial path curvature (held in STANDBY, like the speed) */
    double tx_drop_share;    /* [0..1] share of TX frames dropped */
    double tx_corrupt_share; /* [0..1] share of TX frames sent with a wrong CRC */
    double tx_delay_s;       /* [s] extra latency added to every TX frame */
    double fault_start_s;    /* [s] after start-up the TX faults become active */
    uint32_t tx_freeze_counter; /* 1: alive counters never advance */
    uint32_t tx_silent;         /* 1: publish nothing */
    uint32_t seed;              /* seed of the drop/corrupt draws (deterministic runs) */
    uint32_t reserved;
} ecu_config_t;

/* Every count saturates at UINT32_MAX; the CAN fields saturate at their own width. */
typedef struct {
    uint32_t rx_ok;           /* frames applied (command, heartbeat, path) */
    uint32_t bad_crc;
    uint32_t repeated;
    uint32_t wrong_sequence;
    uint32_t bad_length;
    uint32_t unknown_id;      /* IDs the contract does not define (and extended/RTR/error frames) */
    uint32_t foreign_id;      /* contract IDs the ECU does not consume (objects, own IDs echoed) */
    uint32_t implausible;     /* E2E-valid frames with out-of-range contents */
    uint32_t conflict_events; /* evidence of a second sender on a planner ID */
    uint32_t timeouts;        /* command or heartbeat went stale */
    uint32_t accel_clamps;
    uint32_t jerk_clamps;
    uint32_t curvature_clamps;
    uint32_t curvature_rate_clamps;
    uint32_t lat_accel_clamps;
    uint32_t tx_frames;       /* handed to the HAL */
    uint32_t tx_dropped;      /* dropped by fault injection */
    uint32_t tx_errors;       /* HAL refused */
    uint32_t tx_overflow;     /* delay line full */
    uint32_t overruns;        /* control periods skipped because the loop fell behind */
    uint32_t cycles;          /* control steps run */
    uint32_t resumes;         /* COMMAND_TIMEOUT safe stops that handed control back (RESUMED) */
    uint32_t path_stops;      /* SAFE_STOPs that steered along the planner's last PLANNER_PATH */
} ecu_counters_t;

/* Read-only view for tests and the lock-step driver. */
typedef struct {
    uint64_t now_us;
    uint32_t state;           /* ECU_STATUS STATE value table */
    uint32_t reason;          /* ECU_STATUS REASON value table */
    double accel_request;     /* [m/s^2] applied (limited) acceleration request */
    double curvature_request; /* [1/m] applied (limited) curvature request */
    double x, y, heading;     /* [m, m, rad] */
    double speed;             /* [m/s] */
    double accel;             /* [m/s^2] measured */
    double curvature;         /* [1/m] actual */
    uint32_t cmd_e2e_errors;  /* current saturating error count of PLANNER_COMMAND */
    uint32_t hb_e2e_errors;   /* ... of PLANNER_STATUS */
    uint32_t cmd_fresh;
    uint32_t hb_fresh;
    uint32_t path_fresh;        /* a clean PLANNER_PATH with knots arrived within its timeout */
    uint32_t stop_follows_path; /* this SAFE_STOP steers along the planner's last path */
    double odometer;            /* [m] distance driven since start-up */
} ecu_snapshot_t;

typedef struct {
    e2e_rx_t e2e;
    uint64_t timeout_us;     /* stale after this long without an applied frame */
    uint64_t t_applied_us;   /* arrival of the last applied frame */
    uint32_t ok_streak;      /* consecutive applied frames */
    uint32_t clean_frames;   /* applied frames since the last conflict event */
    uint8_t errors;          /* saturating E2E error count */
    uint8_t conflicts;       /* saturating conflict-event count */
    bool valid;              /* a frame has been applied since start-up */
    bool fresh;
} ecu_stream_t;

typedef struct {
    bool engage_request;
    uint8_t mode;            /* PLANNER_COMMAND MODE value table */
    double accel;            /* [m/s^2] */
    double curvature;        /* [1/m] */
} ecu_command_t;

/* A path as the heading it has at knots along the ECU's odometer (increasing s), and the
 * curvature it goes on with past the last knot. */
typedef struct {
    bool valid;
    uint8_t knots;                   /* entries used */
    double s[ECU_PATH_KNOTS];        /* [m] odometer positions */
    double heading[ECU_PATH_KNOTS];  /* [rad] map-frame heading the path has there */
    double kappa_end;                /* [1/m] past the last knot */
} ecu_path_t;

typedef struct {
    hal_frame_t frame;
    uint64_t due_us;
} ecu_tx_slot_t;

typedef struct {
    const hal_t *hal;
    ecu_config_t cfg;
    bool config_ok;
    uint8_t state;
    uint8_t reason;
    uint8_t planner_state;       /* PLANNER_STATUS STATE of the last applied heartbeat */
    bool implausible_pending;    /* an implausible command arrived since the last step */
    bool e2e_fault_pending;      /* an E2E error count reached its maximum since the last step */
    uint8_t engagement_resumes;  /* RESUMED transitions since the last STANDBY -> ENGAGED */
    uint64_t t_safe_stop_us;     /* entry into the current SAFE_STOP [us] */
    uint64_t period_us;          /* control period [us] */
    uint64_t t_boot_us;
    uint64_t t_now_us;
    uint64_t next_deadline_us;
    ecu_stream_t cmd_rx;
    ecu_stream_t hb_rx;
    ecu_stream_t path_rx;
    ecu_path_t path;             /* the last applied PLANNER_PATH */
    ecu_path_t stop_path;        /* latched on entering SAFE_STOP; invalid: hold the curvature */
    double odometer;             /* [m] distance driven since start-up */
    ecu_command_t cmd;
    double accel_request;        /* [m/s^2] */
    double curvature_request;    /* [1/m] */
    plant_t plant;
    ecu_counters_t n;
    uint8_t tx_counter[ECU_TX_MESSAGES];
    uint32_t rng;
    uint32_t tx_head;
    uint32_t tx_count;
    ecu_tx_slot_t tx_line[ECU_TX_DELAY_SLOTS];
} ecu_t;

void ecu_init(ecu_t *e, const ecu_config_t *cfg, const hal_t *hal);
/* Check and (if valid) cache one received frame; now_us is its arrival time [us]. */
void ecu_rx(ecu_t *e, const hal_frame_t *frame, uint64_t now_us);
/* One control period at now_us: supervise, decide, limit, actuate, publish. */
void ecu_step(ecu_t *e, uint64_t now_us);
/* Serve the bus and run every control period whose deadline is before t_end_us.
 * HAL_OK, or HAL_ERROR when the bus failed. */
int ecu_run_until(ecu_t *e, uint64_t t_end_us);
void ecu_get_snapshot(const ecu_t *e, ecu_snapshot_t *out);
void ecu_get_counters(const ecu_t *e, ecu_counters_t *out);

/* Layout checks for foreign-function callers. */
uint32_t ecu_sizeof(void);
uint32_t ecu_config_sizeof(void);
uint32_t ecu_snapshot_sizeof(void);
uint32_t ecu_counters_sizeof(void);

#endif
