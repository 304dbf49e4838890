/* Vehicle plant: kinematic bicycle (reference point: rear-axle centre) driven by an acceleration
 * and a curvature request, each through a transport delay and a first-order actuator lag.
 * Fixed-step integration in the map frame; no reverse. */
#ifndef ECU_PLANT_H
#define ECU_PLANT_H

#include <stdint.h>

#define PLANT_DELAY_SLOTS (32u) /* ring length: longest transport delay is 31 control periods */

typedef struct {
    double wheelbase;      /* [m] */
    double tau_accel;      /* [s] longitudinal actuator lag (drive/brake torque build-up) */
    double tau_curvature;  /* [s] steering actuator lag */
    double delay_accel;    /* [s] longitudinal transport delay */
    double delay_curvature;/* [s] lateral transport delay */
    uint32_t substeps;     /* integration steps per control period */
} plant_params_t;

extern const plant_params_t PLANT_PARAMS;

typedef struct {
    double x, y;        /* [m] map frame */
    double heading;     /* [rad] counter-clockwise from +x, wrapped to (-pi, pi] */
    double speed;       /* [m/s] >= 0 */
    double accel_act;   /* [m/s^2] actuator output (lagged request) */
    double accel;       /* [m/s^2] measured dv/dt (0 while held at standstill) */
    double curvature;   /* [1/m] actuator output */
    double dt;          /* [s] control period */
    double alpha_accel; /* per-substep lag factors, precomputed from tau */
    double alpha_curvature;
    uint32_t delay_accel_slots;
    uint32_t delay_curvature_slots;
    uint32_t head;
    double accel_line[PLANT_DELAY_SLOTS];     /* delayed requests [m/s^2] */
    double curvature_line[PLANT_DELAY_SLOTS]; /* delayed requests [1/m] */
} plant_t;

void plant_init(plant_t *p, double dt, double x, double y, double heading, double speed, double curvature);
/* Advance one control period with the given requests. */
void plant_step(plant_t *p, double accel_request, double curvature_request);
double plant_yaw_rate(const plant_t *p);   /* [rad/s] */
double plant_lat_accel(const plant_t *p);  /* [m/s^2] */
double plant_steer_angle(const plant_t *p);/* [rad] road-wheel angle */
double plant_wrap_angle(double a);

#endif
