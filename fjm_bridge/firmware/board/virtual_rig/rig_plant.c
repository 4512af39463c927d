/* The virtual rig's plant; see rig_plant.h. */
#include "rig_plant.h"

#include <math.h>

#define TWO_PI 6.28318530717958647692f

/* Right-hand side of eq. (7), motor line divided by J as derived from eq. (6) (fjm_sim.plant.dynamics). */
static void dynamics(const float x[4], float u, float d, float dx[4])
{
    float spring = RIG_K * (x[0] - x[2]);
    /* at 0 V the drive makes no torque: neither N u nor d, and the shorted motor brakes (the sim's
     * drive-off model, fjm_sim.plant.Plant) */
    float brake = u == 0.0f ? RIG_DRIVE_OFF_DAMPING * x[3] : 0.0f;
    if (u == 0.0f) d = 0.0f;
    dx[0] = x[1];
    dx[1] = (-spring - RIG_M * RIG_G * RIG_L * sinf(x[0])) / RIG_I;
    dx[2] = x[3];
    dx[3] = (spring + RIG_N * u + d - brake) / RIG_J;
}

static void rk4(float x[4], float u, float d, float h)
{
    float k1[4], k2[4], k3[4], k4[4], y[4];
    int i;
    dynamics(x, u, d, k1);
    for (i = 0; i < 4; ++i) y[i] = x[i] + 0.5f * h * k1[i];
    dynamics(y, u, d, k2);
    for (i = 0; i < 4; ++i) y[i] = x[i] + 0.5f * h * k2[i];
    dynamics(y, u, d, k3);
    for (i = 0; i < 4; ++i) y[i] = x[i] + h * k3[i];
    dynamics(y, u, d, k4);
    for (i = 0; i < 4; ++i) x[i] += h / 6.0f * (k1[i] + 2.0f * k2[i] + 2.0f * k3[i] + k4[i]);
}

void rig_plant_init(rig_plant_t *p)
{
    int i;
    for (i = 0; i < 4; ++i) p->x[i] = 0.0f;
}

void rig_plant_advance(rig_plant_t *p, float u, float d, uint32_t dt_us)
{
    uint32_t steps, i;
    float h;
    if (u != u) u = 0.0f; /* NaN never reaches the motor */
    if (u > RIG_U_MAX) u = RIG_U_MAX;
    if (u < -RIG_U_MAX) u = -RIG_U_MAX;
    if (dt_us == 0u) return;
    steps = (dt_us + RIG_MAX_STEP_US - 1u) / RIG_MAX_STEP_US;
    h = (float)dt_us * 1e-6f / (float)steps;
    for (i = 0u; i < steps; ++i) rk4(p->x, u, d, h);
}

static int32_t counts(float angle, int32_t cpr)
{
    return (int32_t)floorf(angle * ((float)cpr / TWO_PI) + 0.5f);
}

int32_t rig_link_counts(const rig_plant_t *p)
{
    return counts(p->x[0], RIG_LINK_CPR);
}

int32_t rig_motor_counts(const rig_plant_t *p)
{
    return counts(p->x[2], RIG_MOTOR_CPR);
}
