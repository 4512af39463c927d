/*
 * The flexible-joint manipulator in C for the virtual rig (QEMU board): eq. (6)/(7) of the paper,
 * as fjm_sim/plant.py, integrated with classical RK4 in single precision (the Cortex-M4F's FPU).
 *
 * State x = (q1, q1', q2, q2'): link angle (rad), link velocity (rad/s), motor angle at the gear
 * output (rad), its velocity (rad/s). Input u (V, clamped to +-RIG_U_MAX), disturbance d (N*m).
 * As the sim: at 0 V neither N u nor d acts, and the shorted motor brakes (RIG_DRIVE_OFF_DAMPING).
 * The parameters are those of fjm_description/config/plant.yaml (checked by
 * tests/test_firmware_target.py).
 */
#ifndef FJM_RIG_PLANT_H
#define FJM_RIG_PLANT_H

#include <stdint.h>

#define RIG_M 0.25f   /* link mass, kg */
#define RIG_K 20.0f   /* joint stiffness, N*m/rad */
#define RIG_J 1.0f    /* motor-side inertia, kg*m^2 */
#define RIG_I 0.2f    /* link inertia, kg*m^2 */
#define RIG_G 9.81f   /* m/s^2 */
#define RIG_L 0.35f   /* joint -> link centre of mass, m */
#define RIG_N 30.0f   /* torque per volt, N*m/V */
#define RIG_U_MAX 12.0f
#define RIG_LINK_CPR 4000
#define RIG_MOTOR_CPR 16896
#define RIG_DRIVE_OFF_DAMPING 10.0f /* N*m*s/rad on the motor at 0 V (fjm_sim.plant.DRIVE_OFF_DAMPING) */
#define RIG_MAX_STEP_US 250u /* largest RK4 step (the sim: 10 per 2.5 ms) */

typedef struct {
    float x[4];
} rig_plant_t;

void rig_plant_init(rig_plant_t *p);
/* Hold u (V) and d (N*m) for dt_us microseconds, in RK4 steps of at most RIG_MAX_STEP_US. */
void rig_plant_advance(rig_plant_t *p, float u, float d, uint32_t dt_us);
/* What the counters read: the nearest count, as fjm_sim.encoder.Encoder (phase 0.5). */
int32_t rig_link_counts(const rig_plant_t *p);
int32_t rig_motor_counts(const rig_plant_t *p);

#endif /* FJM_RIG_PLANT_H */
