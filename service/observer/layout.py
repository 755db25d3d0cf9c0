"""The packed layouts of the flight observer's rows, named once (the kernel, the observer and the
estimation loop all index through these names, never by raw offset).

A run is fed two kinds of rows: *position rows*, one per position sample, each producing one
output row, and *input rows* (attitude and thrust samples) that arrive between positions and
are integrated at their own times. ``in_ptr`` (K + 1,) says which input rows precede each
position row: the inputs of position row k are ``inputs[in_ptr[k]:in_ptr[k + 1]]``, in time
order, none later than the position.
"""

# --- position rows (K, POS_COLS) ---
P_T = 0  # autopilot time of the position, s (any origin; strictly increasing within a run)
P_POS = 1  # north, east, down (3 columns), m
P_LANDED = 4  # the autopilot's land detector: 1 landed, 0 airborne, -1 not known
P_ARMED = 5  # 1 armed, 0 disarmed, -1 not known
P_RESTART = 6  # 1: restart the run before this sample (a reboot or reset the loop detected)
POS_COLS = 7

# --- input rows (M, IN_COLS) ---
I_T = 0  # autopilot time of the sample, s
I_KIND = 1  # KIND_ATTITUDE or KIND_THRUST
I_VAL = 2  # attitude: quaternion w, x, y, z (4 columns); thrust: the setpoint in column I_VAL
IN_COLS = 6
KIND_ATTITUDE = 1
KIND_THRUST = 2

# --- step rows (N, STEP_COLS): FlightObserver.step's one sample per run, all at one instant ---
S_DT = 0  # time since the run's last sample, s (> 0)
S_POS = 1  # north, east, down (3), m
S_LANDED = 4  # as P_LANDED
S_ARMED = 5  # as P_ARMED
S_QUAT = 6  # attitude w, x, y, z (4)
S_THRUST = 10  # thrust setpoint (read only when the call has one)
STEP_COLS = 11

# --- output rows (K, OUT_COLS) ---
O_VEL = 0  # velocity estimate, NED (3), m/s
O_POS = 3  # the model's position (3), m
O_RESID = 6  # regression residual: output error of the filter model (3)
O_INNOV = 9  # innovation y - predicted position (3), m
O_PHYS = 12  # probability of the physics model against constant velocity, per axis (3)
O_NOISE = 15  # self-tuned position-noise std per axis (3), m
O_PHASE = 18  # flight phase: PHASE_GROUND or PHASE_AIR
O_INNOV_STD = 19  # predicted std of the innovation (3), m
OUT_COLS = 22

# --- flag rows (K, FLAG_COLS) ---
F_REJECTED = 0  # position rejected on that axis (outlier, 3)
F_ADAPTING = 3  # the weights moved on this sample
F_RESTARTED = 4  # the run (re)started on this sample
F_JUMP = 5  # a position jump (step) was absorbed on some axis
FLAG_COLS = 6

PHASE_GROUND = 0
PHASE_AIR = 1

# --- event counters (N_COUNTS,) ---
C_RESTARTS = 0  # runs restarted after a gap
C_GATED = 1  # axis-samples rejected as outliers
C_TRACK_RESETS = 2  # the track was re-anchored on the measurements (two outliers in a row)
C_JUMPS = 3  # position jumps absorbed
C_LIFTOFFS = 4  # ground -> air transitions
C_TOUCHDOWNS = 5  # air -> ground transitions
C_GROUND_DENIED = 6  # samples the link said "on the ground" (landed, disarmed, idle) while the track moved
N_COUNTS = 7
