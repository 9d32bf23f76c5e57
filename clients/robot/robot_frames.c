/* A robot controller's messages in C, one call each: the sensor frame checked and turned into the arm
 * state's message (the controller's compiled state graph), a setpoint message checked, and the torques'
 * message from a setpoint (its compiled command graph, eqs. 14-15). What the Python path does with
 * protocol.Decoder, RobotController.state_body_from, command_wire and protocol.encode_body, in that order,
 * on the same numbers (tests/clients/robot/test_frames.py compares the two byte for byte).
 *
 * This file follows the CasADi code of the arm's two graphs (clients/robot/native_frames.py puts them
 * together, with STATE_FN, COMMAND_FN and the #defines of the layouts: <BUFFER>_<PART>_AT, the part's first
 * float, and _N, its floats, from the controller's Layouts and the protocol's, in LAYOUT_DEFINES). Messages
 * are little-endian (docs/protocol.md); the Python side builds this only on a little-endian machine. */
#include <math.h>
#include <stdint.h>
#include <string.h>

/* what is copied from one buffer to another is the same size in both, and the readings are the frame's first
 * fields, in order */
_Static_assert(FRAME_Q_AT == STATE_IN_READINGS_Q_AT - STATE_IN_READINGS_AT
               && FRAME_DQ_AT == STATE_IN_READINGS_DQ_AT - STATE_IN_READINGS_AT
               && FRAME_WRENCH_SENSOR_AT == STATE_IN_READINGS_WRENCH_SENSOR_AT - STATE_IN_READINGS_AT,
               "the state graph's readings are not the sensor frame's");
_Static_assert(STATE_OUT_FILTERED_DQ_N == STATE_IN_PREVIOUS_DQ_N && STATE_IN_READINGS_DQ_N == STATE_IN_PREVIOUS_DQ_N
               && STATE_OUT_TERMS_N == COMMAND_IN_TERMS_N && STATE_OUT_STATE_TWIST_N == COMMAND_IN_TWIST_N
               && COMMAND_OUT_MOTION_TORQUE_N == STATE_IN_MOTION_TORQUE_N
               && COMMAND_OUT_INTEGRAL_N == COMMAND_IN_INTEGRAL_N && COMMAND_OUT_TORQUES_N == TORQUE_N,
               "the graphs' buffers do not fit each other");

/* refusals: protocol.Decoder's reasons, in its order of checks, then the sequence window's (admission.py) */
enum { OK = 0, SIZE = 1, MAGIC = 2, VERSION = 3, KIND = 4, NONFINITE = 5, OTHER_ARM = 6, OUT_NONFINITE = 7,
       SATURATED = 8, GRAPH_FAILED = 9, RANGE = 10, OLD = 11, AHEAD = 12 };

/* One kind's bounds (bounds.BodyBounds): |body - center| <= half float by float, a unit quaternion at
 * quaternion_at (-1: none). */
typedef struct {
  const double* center;
  const double* half;
  int32_t quaternion_at;
} Bounds;

typedef struct {
  double* state_in;    /* STATE_IN: q, dq, wrench_sensor, the filtered dq before, the motion torques */
  double* state_out;   /* STATE_OUT: the state graph's outputs end to end */
  double* command_in;  /* COMMAND_IN: setpoint body, the model's terms, the grasp frame's twist, the integral */
  double* command_out; /* COMMAND_OUT: clipped torques, motion torques, integral, saturated (0 or 1) */
  long long* iw;       /* CasADi's integer and real work, for either graph */
  double* w;
  char* state_msg;     /* the ARM_STATE message, HEADER_AT + 8 * STATE_OUT_BODY_N bytes */
  char* torque_msg;    /* the TORQUE_COMMAND message */
  uint64_t tick;       /* of the last frame taken */
  double time;
  int32_t arm;         /* this controller's arm index */
  int32_t started;     /* 0 until the first frame: it starts the velocity filter */
  uint64_t sequence;   /* of the last setpoint checked */
  int64_t first;       /* the sequence window of the next message checked: [first, last] (last < 0: none) */
  int64_t last;
  Bounds frame_bounds;
  Bounds setpoint_bounds;
} RobotFrames;

int STATE_FN(const double** arg, double** res, long long* iw, double* w, int mem);
int COMMAND_FN(const double** arg, double** res, long long* iw, double* w, int mem);

static const char MAGIC_BYTES[4] = {'T', 'N', 'D', 'M'};

static int all_finite(const double* x, int n) {
  for (int i = 0; i < n; ++i) {
    if (!isfinite(x[i])) return 0;
  }
  return 1;
}

static int within(const Bounds* b, const double* body, int n) {
  for (int i = 0; i < n; ++i) {
    if (!(fabs(body[i] - b->center[i]) <= b->half[i])) return 0;
  }
  if (b->quaternion_at >= 0) {
    const double* q = body + b->quaternion_at;
    if (fabs(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] - 1.0) > QUATERNION_TOLERANCE) return 0;
  }
  return 1;
}

/* protocol.Decoder.decode's checks of an arm kind's message (with this arm's index and bounds), then the
 * sequence window [s->first, s->last] */
static int check(const RobotFrames* s, const char* msg, long size, uint16_t kind, long expected_size,
                 int n_floats, const Bounds* bounds, uint64_t* sequence, double* time) {
  if (size < HEADER_AT - 8) return SIZE; /* shorter than the 24-byte header */
  if (memcmp(msg, MAGIC_BYTES, 4) != 0) return MAGIC;
  uint16_t version, code;
  memcpy(&version, msg + 4, 2);
  memcpy(&code, msg + 6, 2);
  if (version != PROTOCOL_VERSION) return VERSION;
  if (code != kind) return KIND;
  if (size != expected_size) return SIZE;
  uint64_t seq;
  memcpy(&seq, msg + 8, 8);
  memcpy(time, msg + 16, 8);
  if (!isfinite(*time)) return NONFINITE;
  double body[n_floats];
  memcpy(body, msg + HEADER_AT, 8 * n_floats);
  if (!all_finite(body, n_floats)) return NONFINITE;
  int32_t arm;
  memcpy(&arm, msg + HEADER_AT - 8, 4);
  if (arm != s->arm) return OTHER_ARM;
  if (!(0.0 <= *time && *time <= MAX_TIME) || !within(bounds, body, n_floats)) return RANGE;
  if (s->first > 0 && seq < (uint64_t)s->first) return OLD;
  if (s->last < 0 || seq > (uint64_t)s->last) return AHEAD;
  *sequence = seq;
  return OK;
}

static void header(char* out, uint16_t kind, uint64_t sequence, double time, int32_t arm) {
  uint16_t version = PROTOCOL_VERSION;
  memcpy(out, MAGIC_BYTES, 4);
  memcpy(out + 4, &version, 2);
  memcpy(out + 6, &kind, 2);
  memcpy(out + 8, &sequence, 8);
  memcpy(out + 16, &time, 8);
  memcpy(out + 24, &arm, 4);
  memset(out + 28, 0, 4);
}

/* A sensor frame: checked, the state graph run, the ARM_STATE message written; the twist and the terms the
 * command graph reads put in place. Refused (nothing taken): a refusal's code. */
int tandem_robot_frame(RobotFrames* s, const char* msg, long size) {
  uint64_t sequence;
  double time;
  int code = check(s, msg, size, SENSOR_FRAME_KIND, HEADER_AT + 8 * FRAME_N, FRAME_N, &s->frame_bounds,
                   &sequence, &time);
  if (code != OK) return code;
  double* in = s->state_in;
  memcpy(in + STATE_IN_READINGS_AT, msg + HEADER_AT + 8 * FRAME_Q_AT, 8 * STATE_IN_READINGS_N);
  /* the filtered dq before: the state graph's last, or this reading's dq at the first frame */
  const double* previous = s->started ? s->state_out + STATE_OUT_FILTERED_DQ_AT : in + STATE_IN_READINGS_DQ_AT;
  memcpy(in + STATE_IN_PREVIOUS_DQ_AT, previous, 8 * STATE_IN_PREVIOUS_DQ_N);
  s->started = 1;
  const double* arg[WORK_ARGS] = {in};
  double* res[WORK_RES] = {s->state_out};
  if (STATE_FN(arg, res, s->iw, s->w, 0) != 0) return GRAPH_FAILED;
  s->tick = sequence;
  s->time = time;
  memcpy(s->command_in + COMMAND_IN_TERMS_AT, s->state_out + STATE_OUT_TERMS_AT, 8 * COMMAND_IN_TERMS_N);
  memcpy(s->command_in + COMMAND_IN_TWIST_AT, s->state_out + STATE_OUT_STATE_TWIST_AT, 8 * COMMAND_IN_TWIST_N);
  const double* wire = s->state_out + STATE_OUT_BODY_AT;
  if (!all_finite(wire, STATE_OUT_BODY_N)) return OUT_NONFINITE;
  header(s->state_msg, ARM_STATE_KIND, sequence, time, s->arm);
  memcpy(s->state_msg + HEADER_AT, wire, 8 * STATE_OUT_BODY_N);
  return OK;
}

/* A setpoint message checked (its sequence number kept in `sequence`), or a refusal's code. */
int tandem_robot_setpoint(RobotFrames* s, const char* msg, long size) {
  double time;
  return check(s, msg, size, ARM_SETPOINT_KIND, HEADER_AT + 8 * COMMAND_IN_SETPOINT_N, COMMAND_IN_SETPOINT_N,
               &s->setpoint_bounds, &s->sequence, &time);
}

/* The torques for the last frame from a checked setpoint message: the command graph run, the integral and
 * the motion torques kept for the next cycle, the TORQUE_COMMAND message written. OK, or SATURATED when the
 * torques were clipped; OUT_NONFINITE when a torque is not a number (nothing written). */
int tandem_robot_command(RobotFrames* s, const char* setpoint_msg) {
  memcpy(s->command_in + COMMAND_IN_SETPOINT_AT, setpoint_msg + HEADER_AT, 8 * COMMAND_IN_SETPOINT_N);
  const double* arg[WORK_ARGS] = {s->command_in};
  double* res[WORK_RES] = {s->command_out};
  if (COMMAND_FN(arg, res, s->iw, s->w, 0) != 0) return GRAPH_FAILED;
  const double* out = s->command_out;
  /* the motion torques, for the next state, and the integral */
  memcpy(s->state_in + STATE_IN_MOTION_TORQUE_AT, out + COMMAND_OUT_MOTION_TORQUE_AT, 8 * COMMAND_OUT_MOTION_TORQUE_N);
  memcpy(s->command_in + COMMAND_IN_INTEGRAL_AT, out + COMMAND_OUT_INTEGRAL_AT, 8 * COMMAND_OUT_INTEGRAL_N);
  const double* torques = out + COMMAND_OUT_TORQUES_AT;
  if (!all_finite(torques, COMMAND_OUT_TORQUES_N)) return OUT_NONFINITE;
  header(s->torque_msg, TORQUE_COMMAND_KIND, s->tick, s->time, s->arm);
  memcpy(s->torque_msg + HEADER_AT + 8 * TORQUE_TORQUES_AT, torques, 8 * COMMAND_OUT_TORQUES_N);
  return out[COMMAND_OUT_SATURATED_AT] != 0.0 ? SATURATED : OK;
}
