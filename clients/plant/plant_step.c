/* One control period of the cell without a wall, in one call from Python: the torques checked and
 * applied, the physics substeps (mj_step2 then mj_step1, as Plant.step), the sensors read, and the
 * true state a run's log keeps gathered from MuJoCo's data (Plant.truth_state_row).
 *
 * The reading is the numpy sensor model's, operation for operation (clients/plant/sensors.py):
 * y = rint((raw + noise) * sign / step) * step, or y = raw * sign with the sensors off. Built with
 * -ffp-contract=off, so the numbers are the Python path's bit for bit (tests/clients/plant/test_plant.py). */
#include <math.h>
#include <mujoco/mujoco.h>

typedef struct {
  const mjModel* model;
  mjData* data;
  const double* torques;         /* n_torques, the caller's input buffer */
  int n_torques;                 /* n_arms * dof: MuJoCo's first actuators, arm by arm */
  int substeps;
  const double* noise;           /* NOISE_BATCH x n_raw, bias folded in, raw sign convention */
  const double* signed_inv_step; /* n_raw */
  const double* step;            /* n_raw */
  const double* sign;            /* n_raw */
  int n_raw;                     /* n_arms * (2 dof + 6): MuJoCo's first sensor values, arm by arm */
  double* reading;               /* n_raw, the output */
  const double* const* truth_of; /* n_truth addresses in MuJoCo's data */
  int n_truth;
  double* truth;                 /* n_truth, the output */
} PlantStep;

/* 0 after one period; 1 when a torque is not finite (then nothing is applied and no time passes).
 * noise_row: the row of the noise batch for this tick, or -1 for exact readings. */
int tandem_plant_step(const PlantStep* s, int noise_row) {
  for (int i = 0; i < s->n_torques; ++i) {
    if (!isfinite(s->torques[i])) return 1;
  }
  for (int i = 0; i < s->n_torques; ++i) s->data->ctrl[i] = s->torques[i];
  for (int k = 0; k < s->substeps; ++k) {
    mj_step2(s->model, s->data);
    mj_step1(s->model, s->data);
  }
  const double* raw = s->data->sensordata;
  if (noise_row < 0) {
    for (int i = 0; i < s->n_raw; ++i) s->reading[i] = raw[i] * s->sign[i];
  } else {
    const double* noise = s->noise + (long)noise_row * s->n_raw;
    for (int i = 0; i < s->n_raw; ++i) {
      double y = raw[i] + noise[i];
      y = y * s->signed_inv_step[i];
      y = rint(y);
      s->reading[i] = y * s->step[i];
    }
  }
  for (int i = 0; i < s->n_truth; ++i) s->truth[i] = *s->truth_of[i];
  return 0;
}
