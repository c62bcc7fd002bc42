"""Every row and column index of the compiled kernels' tables and state arrays, in one module.

The kernels pass per-robot parameters and states as plain float arrays whose rows or columns are
named here; numba reads these module constants as compile-time constants. Every constant below is
in the tables (``tests/test_kernel_package.py`` checks each name and its index), under the array
it indexes and the function that builds that array. Shapes: B batch entries, N robots, W wheels.

The law's parameter table ``p`` ``(NUM_PARAMS, B, N)``, built by :func:`carform_mj.kernels.param_table`
(rows ``P_AWARE`` on: the saturation-aware law only, 0 for the paper's law):

=====================  ===  =========================================================================
name                   row  meaning
=====================  ===  =========================================================================
``P_L3``               0    wheelbase l3 [m]
``P_E``                1    control-point distance e [m]
``P_STEER_LIMIT``      2    steering limit b* [rad] (``inf``: none)
``P_V_MAX``            3    bound on \\|v\\| [1/s] (``inf``: none)
``P_U_MAX``            4    bound on \\|u\\| [rad/s] (``inf``: none)
``P_K``                5    law gain k [1/s]
``P_KS``               6    anti-windup gain k_s [1/s]
``P_RADIUS``           7    avoidance radius R [m]
``P_SAFETY``           8    safety distance r [m]
``P_GAIN``             9    avoidance gain [m²/s] (0: no field)
``P_REACH``            10   sensing reach [m]
``P_SWIRL``            11   turn of the repulsion [rad]
``P_MAX_RATE``         12   bound on the field [m/s]
``P_CBF_RATE``         13   CBF rate γ [1/s] (0: no filter)
``P_AWARE``            14   1: the saturation-aware law, 0: the paper's
``P_ALPHA_SPEED``      15   bound on \\|α̇\\|, l3·v_max [m/s] (0: none)
``P_LATERAL``          16   lateral-acceleration bound [m/s²] (0: none)
``P_STALL``            17   stall-escape speed, a fraction of the desired \\|α̇\\|
``P_FIELD_STEER``      18   share of the avoidance field kept across the wheel
``P_BLOCK_COMMAND``    19   blocked drive: the command above which it counts, a fraction of v_max
``P_BLOCK_RATIO``      20   blocked drive: the measured share of the command below which it counts
``P_BLOCK_TIME``       21   blocked drive: the time it must last [s]
``P_ESCAPE_TIME``      22   the escape's back-off time [s]
``P_ESCAPE_SPEED``     23   the escape's speed, a fraction of v_max
``P_BLOCK_DECEL``      24   blocked drive: the slowing [v_max/s] that makes moving against it braking
``P_BRAKE``            25   the deceleration the feedback can be braked from [m/s²] (0: none)
``NUM_PARAMS``         26   the table's rows
=====================  ===  =========================================================================

The steering angle the law feeds back (the kernels' ``feedback``, :class:`~carform_mj.kernels.Laws`;
``FEEDBACK`` maps :data:`carform_mj.control.STEER_FEEDBACK`'s names to these codes):

=====================  ====  ========================================================================
name                   code  meaning
=====================  ====  ========================================================================
``FB_PHYSICAL``        0     the measured wheel angle
``FB_INTERNAL``        1     the anti-windup state itself
``FB_COMMANDED``       2     its saturation, the servo's target
=====================  ====  ========================================================================

The law's per-robot work array ``scratch`` ``(N, SCRATCH)`` (:func:`carform_mj.kernels.law`):

=====================  ===  =========================================================================
name                   col  meaning
=====================  ===  =========================================================================
``S_AX``               0    α as the robot measures it, x [m]
``S_AY``               1    α as the robot measures it, y [m]
``S_CB``               2    cos of its fed-back β
``S_SB``               3    sin of its fed-back β
``S_CT``               4    cos of its measured θ
``S_ST``               5    sin of its measured θ
``S_TX``               6    its true α, x [m] (what the others sense)
``S_TY``               7    its true α, y [m]
``S_CBF``              8    three columns (8–10): the CBF filter's constraint rows
``S_SAT``              11   +1/−1 while the anti-windup state is at the upper/lower limit, else 0
``S_SPD``              12   the car's measured v [1/s] (NaN: none)
``S_HEAD``             13   the avoidance grid: each cell's first robot (``grid_build``)
``S_NEXT``             14   the avoidance grid: the next robot in the cell (−1: the end)
``S_LIST``             15   the avoidance grid: one robot's candidates
``S_META``             16   the avoidance grid: cell size, corner, columns, rows, candidates' robot
``SCRATCH``            17   the array's columns
=====================  ===  =========================================================================

The actuated backend's per-robot actuator table ``a`` ``(NUM_ACT, B, N)``, built by
:func:`carform_mj.mujoco_car.act_table`:

=====================  ===  =========================================================================
name                   row  meaning
=====================  ===  =========================================================================
``A_STEER_INERTIA``    0    steering inertia J_s [kg·m²]
``A_STEER_KP``         1    steering position servo's kp [N·m/rad]
``A_STEER_KV``         2    steering position servo's kv [N·m·s/rad]
``A_STEER_FORCE``      3    steering servo's force range [N·m]
``A_V_INERTIA``        4    rolling inertia referred to v at β = 0, J_v [kg·m²]
``A_V_TURN``           5    its change per sin²β [kg·m²]
``A_L1``               6    half track l1 [m]
``A_L3``               7    wheelbase l3 [m]
``A_RADIUS``           8    wheel radius r [m]
``A_STEER_LIMIT``      9    steering limit [rad]
``A_MAX_STEER_RATE``   10   steering rate limit [rad/s] (``inf``: none)
``A_MAX_WHEEL_SPEED``  11   wheel speed limit [rad/s]
``A_LEAD``             12   the drive feedforward's lead [s] (0: none)
``A_ACCEL``            13   the drive feedforward's traction limit [m/s²]
``NUM_ACT``            14   the table's rows
=====================  ===  =========================================================================

The actuated backend's dynamic body (``[physics] tyre = "slip"``): its per-robot table ``dyn``
``(NUM_DYN, B, N)``, built by :func:`carform_mj.dynamics.dyn_table`:

=====================  ===  =========================================================================
name                   row  meaning
=====================  ===  =========================================================================
``D_MASS``             0    the car's mass M [kg]
``D_YAW_INERTIA``      1    yaw inertia I_z about the centre of mass [kg·m²]
``D_CG_X``             2    centre of mass x, chassis frame [m]
``D_CG_Y``             3    centre of mass y, chassis frame [m]
``D_CG_HEIGHT``        4    centre of mass height h_c [m]
``D_STIFFNESS``        5    tyre slip stiffness C_S [1/rad]
``D_FRICTION``         6    tyre friction μ
``D_BOX_X``            7    chassis box centre x, chassis frame [m]
``D_BOX_HALF_LENGTH``  8    chassis box half length [m]
``D_BOX_HALF_WIDTH``   9    chassis box half width [m]
``D_BOX_FRICTION``     10   the box contact's friction
``D_BOX_TIMECONST``    11   its MuJoCo solref time constant [s]
``D_BOX_DAMPRATIO``    12   its MuJoCo solref damping ratio
``D_CONTACTS``         13   1: the entry's cars collide, 0: they pass through
``D_IMP_MIN``          14   its MuJoCo solimp d_min
``D_IMP_MAX``          15   its MuJoCo solimp d_max
``D_IMP_WIDTH``        16   its MuJoCo solimp width [m]
``D_IMP_MID``          17   its MuJoCo solimp midpoint
``D_IMP_POWER``        18   its MuJoCo solimp power
``D_IMPRATIO``         19   the model's impratio
``D_INVWEIGHT``        20   the chassis body's translational inverse weight [1/kg] (body_invweight0)
``D_BOX_HEIGHT``       21   the box centre's height above the floor [m], where contact forces act
``NUM_DYN``            22   the table's rows
=====================  ===  =========================================================================

The actuated backend's state ``x``: two layouts that share their first five columns. The rolling
body of eq. (2) is ``(B, N, ACT_STATE)`` and ends with v (:func:`carform_mj.kernels.actuated_rates`);
the dynamic body is ``(B, N, DYN_BASE + 3·W)`` and has the centre of mass's velocity from column 5
on, then per wheel w its spin [rad/s] at ``X_SPIN + w`` and its carcass deflection [m] along the
wheel at ``X_SPIN + W + w`` and across it at ``X_SPIN + 2·W + w``
(:func:`carform_mj.kernels.dynamic_rates`). So column 5 is ``X_V`` in one and ``X_U`` in the other:

=====================  ===  =========================================================================
name                   col  meaning
=====================  ===  =========================================================================
``X_X``                0    both bodies: the rear-axle origin's x [m]
``X_Y``                1    both bodies: its y [m]
``X_THETA``            2    both bodies: the heading θ [rad]
``X_BETA``             3    both bodies: the steering angle β [rad]
``X_BETA_RATE``        4    both bodies: the steering rate β̇ [rad/s]
``X_V``                5    rolling body: the input v [1/s]
``ACT_STATE``          6    rolling body: the state's columns
``X_U``                5    dynamic body: the centre of mass's forward velocity u [m/s]
``X_W``                6    dynamic body: its leftward velocity w [m/s] (chassis frame)
``X_R``                7    dynamic body: the yaw rate r [rad/s]
``X_AX``               8    dynamic body: the last step's load-transfer acceleration a_x [m/s²]
``X_AY``               9    dynamic body: a_y [m/s²] (chassis frame)
``X_SPIN``             10   dynamic body: the first wheel's spin; the per-wheel columns follow
``DYN_BASE``           10   dynamic body: the body's columns before the per-wheel ones
=====================  ===  =========================================================================
"""

# The law's parameter table (param_table).
P_L3, P_E, P_STEER_LIMIT, P_V_MAX, P_U_MAX, P_K, P_KS = 0, 1, 2, 3, 4, 5, 6
P_RADIUS, P_SAFETY, P_GAIN, P_REACH, P_SWIRL, P_MAX_RATE, P_CBF_RATE = 7, 8, 9, 10, 11, 12, 13
P_AWARE, P_ALPHA_SPEED, P_LATERAL, P_STALL, P_FIELD_STEER = 14, 15, 16, 17, 18
# The saturation-aware law's blocked-drive escape (control.blocked_escape: its constants).
P_BLOCK_COMMAND, P_BLOCK_RATIO, P_BLOCK_TIME, P_ESCAPE_TIME, P_ESCAPE_SPEED = 19, 20, 21, 22, 23
P_BLOCK_DECEL = 24
P_BRAKE = 25
NUM_PARAMS = 26

# The steering angle the law feeds back (Laws.feedback): the measured wheel, the anti-windup
# state, or its saturation, the servo's target (control.STEER_FEEDBACK).
FB_PHYSICAL, FB_INTERNAL, FB_COMMANDED = 0, 1, 2
FEEDBACK = {"physical": FB_PHYSICAL, "internal": FB_INTERNAL, "commanded": FB_COMMANDED}

# Columns of the law's scratch array.
S_AX, S_AY, S_CB, S_SB, S_CT, S_ST, S_TX, S_TY, S_CBF, S_SAT, S_SPD = 0, 1, 2, 3, 4, 5, 6, 7, 8, 11, 12
SCRATCH = 13
# The spatial grid of the avoidance field and the CBF filter (grid_build) keeps its bucket lists in
# four more columns after the law's own, wherever those end.
S_HEAD, S_NEXT, S_LIST, S_META = SCRATCH, SCRATCH + 1, SCRATCH + 2, SCRATCH + 3
SCRATCH += 4

# The actuated backend's actuator table (mujoco_car.act_table).
A_STEER_INERTIA, A_STEER_KP, A_STEER_KV, A_STEER_FORCE, A_V_INERTIA, A_V_TURN = 0, 1, 2, 3, 4, 5
A_L1, A_L3, A_RADIUS, A_STEER_LIMIT, A_MAX_STEER_RATE, A_MAX_WHEEL_SPEED = 6, 7, 8, 9, 10, 11
A_LEAD, A_ACCEL = 12, 13  # the drive feedforward's lead [s] (0: none) and traction limit [m/s²]
NUM_ACT = 14

# The dynamic body's table (dynamics.dyn_table).
D_MASS, D_YAW_INERTIA, D_CG_X, D_CG_Y, D_CG_HEIGHT, D_STIFFNESS, D_FRICTION = 0, 1, 2, 3, 4, 5, 6
D_BOX_X, D_BOX_HALF_LENGTH, D_BOX_HALF_WIDTH = 7, 8, 9
D_BOX_FRICTION, D_BOX_TIMECONST, D_BOX_DAMPRATIO, D_CONTACTS = 10, 11, 12, 13
D_IMP_MIN, D_IMP_MAX, D_IMP_WIDTH, D_IMP_MID, D_IMP_POWER = 14, 15, 16, 17, 18
D_IMPRATIO, D_INVWEIGHT, D_BOX_HEIGHT = 19, 20, 21
NUM_DYN = 22

# The actuated state: the columns both bodies share, then the rolling body's v ...
X_X, X_Y, X_THETA, X_BETA, X_BETA_RATE, X_V = 0, 1, 2, 3, 4, 5
ACT_STATE = 6
# ... or the dynamic body's velocities, stored acceleration and per-wheel columns.
X_U, X_W, X_R, X_AX, X_AY, X_SPIN = 5, 6, 7, 8, 9, 10
DYN_BASE = X_SPIN  # the body's columns; the per-wheel ones follow
