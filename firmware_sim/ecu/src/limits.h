/* The ECU's own limits, independent of the planner. One const table (limits.c) holds every
 * number; docs/ecu.md explains each one. */
#ifndef ECU_LIMITS_H
#define ECU_LIMITS_H

#include <stdint.h>

#define LIMITS_SPEED_POINTS (5u)

typedef struct {
    double speed[LIMITS_SPEED_POINTS]; /* breakpoints [m/s], increasing */
    double value[LIMITS_SPEED_POINTS]; /* limit at each breakpoint; linear in between, flat outside */
} limits_curve_t;

typedef struct {
    /* Longitudinal command limits. */
    double accel_min;           /* [m/s^2] strongest braking the planner may command */
    double accel_max;           /* [m/s^2] strongest acceleration the planner may command */
    double jerk_max;            /* [m/s^3] |rate| of the applied acceleration request */
    /* Lateral command limits. */
    limits_curve_t curvature_max;      /* |kappa| [1/m] over speed: steering geometry, stability */
    limits_curve_t curvature_rate_max; /* |d kappa/dt| [1/(m s)] over speed: steer rate, lat jerk */
    double lat_accel_max;       /* [m/s^2] |v^2 kappa| */
    double lat_speed_floor;     /* [m/s] speed below which the lat-accel bound is not applied */
    /* Safe stop. */
    double safe_stop_decel;     /* [m/s^2] target deceleration (negative) */
    double safe_stop_jerk;      /* [m/s^3] |jerk| of the safe-stop request, below the 5 m/s^3 bound */
    double safe_stop_horizon;   /* [s] speed look-ahead that releases the brake before standstill */
    double safe_stop_creep_decel; /* [m/s^2] least braking while still rolling, so it stops */
    /* Engagement and supervision. */
    uint32_t engage_min_ok_frames; /* consecutive clean command frames needed before engaging */
    uint32_t timeout_cycles;       /* a message is stale after this many of its cycle times */
    uint8_t e2e_error_max;         /* saturating E2E error count; reaching it is an E2E fault */
    uint8_t conflict_max;          /* sequence-conflict events that mean a second sender */
    uint32_t conflict_decay_frames;/* clean frames that forgive one conflict event */
    /* Resume after a transient command timeout (see docs/ecu.md, "Transient command loss"). */
    double resume_window_s;        /* [s] a COMMAND_TIMEOUT safe stop may resume only this long */
    uint8_t resume_max;            /* resumes allowed per engagement; then the stop is latched */
    /* Initial-condition plausibility (a bad start-up configuration is a FAULT). */
    double init_speed_max;      /* [m/s] */
    double init_curvature_max;  /* [1/m] |initial curvature| */
    double init_position_max;   /* [m] |x|, |y| that the EGO_POSE fields can carry */
    double tx_delay_max_s;      /* [s] largest injectable TX delay the delay line can hold */
} ecu_limits_t;

extern const ecu_limits_t ECU_LIMITS;

/* Piecewise-linear lookup of a curve at speed v [m/s]. */
double limits_curve_eval(const limits_curve_t *curve, double v);

#endif
