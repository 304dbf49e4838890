#include "limits.h"

/* Why these numbers (see docs/ecu.md for the full table):
 * - accel: -5 m/s^2 lets a planner brake hard for an obstacle; +3 m/s^2 is well above the comfort
 *   envelope (nuPlan 2.4 m/s^2) yet below what a passenger car engine cannot be asked to do safely.
 * - jerk 10 m/s^3: twice the comfort bound, so a healthy planner never hits it, while a step
 *   command (a planner bug) is turned into a 0.5 s ramp for a 5 m/s^2 change.
 * - curvature: 0.20 1/m at parking speed is tan(0.51 rad)/2.8 m, inside the steering stop; it
 *   falls with speed because a stable vehicle never needs more at speed.
 * - curvature rate: 0.20 1/(m s) is a road-wheel rate of about 0.56 rad/s at low speed; from
 *   10 m/s on it keeps the lateral jerk v^2 d(kappa)/dt at 5 m/s^3.
 * - lateral accel 3 m/s^2: the ISO 11270 lane-keeping bound used by production lateral control.
 * - safe stop -3 m/s^2 with 4 m/s^3 (margin under the 5 m/s^3 bound), holding the last curvature;
 *   the brake is released on the speed predicted 0.44 s ahead (2 x actuator lag + delay) so the
 *   deceleration has faded when the wheels stop, and never below 0.04 m/s^2 while rolling, so the
 *   stop always completes (the step to zero at standstill is then < 5 m/s^3 over one 10 ms period).
 * - resume 0.3 s, 3 times: a command stream that was lost for 3 periods (60 ms, which a dead
 *   planner and a burst of lost frames look alike for) and then re-qualifies with 5 clean frames
 *   takes back control from the safe stop; 0.3 s of the 4 m/s^3 ramp costs at most 1.2 m/s^2 of
 *   braking. A fourth interruption in one engagement, or a longer one, is a link fault: latched.
 */
const ecu_limits_t ECU_LIMITS = {
    .accel_min = -5.0,
    .accel_max = 3.0,
    .jerk_max = 10.0,
    .curvature_max = {
        .speed = {0.0, 5.0, 10.0, 20.0, 40.0},
        .value = {0.20, 0.15, 0.06, 0.012, 0.003},
    },
    .curvature_rate_max = {
        .speed = {0.0, 5.0, 10.0, 20.0, 40.0},
        .value = {0.20, 0.12, 0.05, 0.0125, 0.003125},
    },
    .lat_accel_max = 3.0,
    .lat_speed_floor = 0.5,
    .safe_stop_decel = -3.0,
    .safe_stop_jerk = 4.0,
    .safe_stop_horizon = 0.44,
    .safe_stop_creep_decel = 0.04,
    .engage_min_ok_frames = 5u,
    .timeout_cycles = 3u,
    .e2e_error_max = 5u,
    .conflict_max = 2u,
    .conflict_decay_frames = 50u,
    .resume_window_s = 0.3,
    .resume_max = 3u,
    .init_speed_max = 60.0,
    .init_curvature_max = 0.2, /* a 5 m radius: the planner's own curvature bound */
    .init_position_max = 5242.0,
    .tx_delay_max_s = 0.5,
};

double limits_curve_eval(const limits_curve_t *curve, double v)
{
    double result = curve->value[LIMITS_SPEED_POINTS - 1u];
    if (v <= curve->speed[0]) {
        result = curve->value[0];
    } else {
        for (uint32_t i = 1u; i < LIMITS_SPEED_POINTS; i++) {
            if (v <= curve->speed[i]) {
                const double span = curve->speed[i] - curve->speed[i - 1u];
                const double w = (v - curve->speed[i - 1u]) / span;
                result = curve->value[i - 1u] + w * (curve->value[i] - curve->value[i - 1u]);
                break;
            }
        }
    }
    return result;
}
