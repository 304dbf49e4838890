#include "plant.h"

#include <math.h>

#define PI (3.14159265358979323846)

/* A mid-size passenger car: lags and delays of a typical by-wire drivetrain and steering. */
const plant_params_t PLANT_PARAMS = {
    .wheelbase = 2.8,
    .tau_accel = 0.20,
    .tau_curvature = 0.10,
    .delay_accel = 0.04,
    .delay_curvature = 0.03,
    .substeps = 10u,
};

double plant_wrap_angle(double a)
{
    double w = fmod(a + PI, 2.0 * PI);
    if (w < 0.0) {
        w += 2.0 * PI;
    }
    return w - PI;
}

static uint32_t delay_slots(double delay, double dt)
{
    double slots = floor(delay / dt + 0.5);
    if (slots < 0.0) {
        slots = 0.0;
    }
    if (slots > (double)(PLANT_DELAY_SLOTS - 1u)) {
        slots = (double)(PLANT_DELAY_SLOTS - 1u);
    }
    return (uint32_t)slots;
}

void plant_init(plant_t *p, double dt, double x, double y, double heading, double speed, double curvature)
{
    const double h = dt / (double)PLANT_PARAMS.substeps;
    p->x = x;
    p->y = y;
    p->heading = plant_wrap_angle(heading);
    p->speed = (speed > 0.0) ? speed : 0.0;
    p->accel_act = 0.0;
    p->accel = 0.0;
    p->curvature = curvature;
    p->dt = dt;
    /* Exact discretisation of a first-order lag over one substep. */
    p->alpha_accel = 1.0 - exp(-h / PLANT_PARAMS.tau_accel);
    p->alpha_curvature = 1.0 - exp(-h / PLANT_PARAMS.tau_curvature);
    p->delay_accel_slots = delay_slots(PLANT_PARAMS.delay_accel, dt);
    p->delay_curvature_slots = delay_slots(PLANT_PARAMS.delay_curvature, dt);
    p->head = 0u;
    for (uint32_t i = 0u; i < PLANT_DELAY_SLOTS; i++) {
        p->accel_line[i] = 0.0;
        p->curvature_line[i] = curvature; /* steady in the curve: the delay line holds it too */
    }
}

void plant_step(plant_t *p, double accel_request, double curvature_request)
{
    const double h = p->dt / (double)PLANT_PARAMS.substeps;
    /* Transport delay: write now, read what was written `slots` periods ago. */
    p->accel_line[p->head] = accel_request;
    p->curvature_line[p->head] = curvature_request;
    const double a_in = p->accel_line[(p->head + PLANT_DELAY_SLOTS - p->delay_accel_slots) % PLANT_DELAY_SLOTS];
    const double k_in =
        p->curvature_line[(p->head + PLANT_DELAY_SLOTS - p->delay_curvature_slots) % PLANT_DELAY_SLOTS];
    p->head = (p->head + 1u) % PLANT_DELAY_SLOTS;

    double measured = 0.0;
    for (uint32_t i = 0u; i < PLANT_PARAMS.substeps; i++) {
        p->accel_act += (a_in - p->accel_act) * p->alpha_accel;
        p->curvature += (k_in - p->curvature) * p->alpha_curvature;
        /* No reverse: braking at standstill holds the vehicle instead of pushing it backwards. */
        double a = p->accel_act;
        if ((p->speed <= 0.0) && (a < 0.0)) {
            a = 0.0;
        }
        const double v0 = p->speed;
        double v1 = v0 + a * h;
        if (v1 < 0.0) {
            v1 = 0.0;
        }
        measured = (v1 - v0) / h;
        /* Midpoint rule in speed and heading: second order, so a constant-curvature run closes a
         * circle of radius 1/kappa far inside the 1 % the plant test allows. */
        const double v_mid = 0.5 * (v0 + v1);
        const double dpsi = v_mid * p->curvature * h;
        const double psi_mid = p->heading + 0.5 * dpsi;
        p->x += v_mid * h * cos(psi_mid);
        p->y += v_mid * h * sin(psi_mid);
        p->heading = plant_wrap_angle(p->heading + dpsi);
        p->speed = v1;
    }
    p->accel = measured;
}

double plant_yaw_rate(const plant_t *p)
{
    return p->speed * p->curvature;
}

double plant_lat_accel(const plant_t *p)
{
    return p->speed * p->speed * p->curvature;
}

double plant_steer_angle(const plant_t *p)
{
    return atan(PLANT_PARAMS.wheelbase * p->curvature);
}
