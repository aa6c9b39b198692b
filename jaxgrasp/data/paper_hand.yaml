# The four-fingered hand of Nakashima et al., "Synthesis of Stable Grasp by Four-Fingered Robot
# Hand for Pick-and-Place of Assembling Parts", Sec. 2.1 (Figs. 3-6), in SI units
# (m, rad, kg, N·m, N). Read by jaxgrasp.hand.paper_hand(); schema checked by load_hand().
#
# Printed values are converted from the paper's mm/deg (seed/examples.json, "hand_sec_2_1";
# tests/test_hand.py checks them against that file). Every value the paper does not give is
# marked INFERRED with the reason. The friction coefficient (mu = 2.86, urethane on the mirror)
# is a property of the part, not of the hand: it lives in the catalog.
#
# Frames (Fig. 5 is missing from the extracted paper, so the layout below is INFERRED; see
# bench/search_hand_layout.py for the search that checks it against Examples 1 and 3):
# - Sigma_h: fingers point along +Y_h (gravity in Example 3 is +Y_h). Base frames Sigma_i0 sit in
#   the plane Y_h = 0. A point maps Sigma_i0 -> Sigma_h as p_h = base_origin + base_rotation @ p.
# - In Sigma_i0 (eq. 1): q2 turns the finger about y_b, the prismatic q1 moves it along z_b, and at
#   q2 = q3 + q4 = 0 the pad normal Z5 (outward of the pad, along the push) is -x_b for fingers
#   0, 2 and +x_b for fingers 1, 3.
# - Layout: fingers 0 and 1 face each other across Z_h (L1 = 0.176 m apart): finger 0 at -Z_h
#   pushing +Z_h, finger 1 at +Z_h pushing -Z_h; fingers 3 and 2 likewise, at -X_h of fingers 0
#   and 1. Finger 0: x_b = -Z_h, y_b = +Y_h, z_b = +X_h; finger 1: the same (it is finger 0's
#   mirror image, see Y34/Y45); fingers 2, 3: the base turned 180 deg about Y_h
#   (x_b = +Z_h, z_b = -X_h). q1 moves fingers 0 and 1 along +X_h, AWAY from fingers 3 and 2:
#   the q2 axes of fingers 0 and 3 are L2 = L2_min + q1 apart (0.048 m at q1 = 0, 0.158 m at
#   q1 = 0.110 m).
#   Why this layout: with it, the joint-2 ranges let each finger turn its pad 90 deg toward the
#   opposite pair and 26 deg away, and every q2 the example normals call for is inside its
#   range (Ex. 3 contact C needs q2 = 63.7 deg). The other orientation (fingers 3/2 on the far
#   side, L2 = L2_max - q1) needs q2 = -63.7 deg at C (range -26..90 deg) and puts the q2 axes
#   of fingers 0 and 3 0.158 m apart at q1 = 0 while the Example 1 contacts are 0.072 m apart:
#   no theta_bar < 45 deg reaches Example 1 or 3 with it.
# - Example data (Sigma_m -> Sigma_h) use (X_h, Y_h, Z_h) = (Z_m, Y_m, -X_m): the paper's
#   "(X_h, Y_h, Z_h) coincides with (Z_m, Y_m, X_m)" is a reflection (det -1), impossible for two
#   right-handed frames; negating Z keeps X_h, Y_h and the printed Example 3 p_m,xz as printed.
#   See pipeline.examples.EXAMPLE_R_HM / EXAMPLE_P_M_XZ / EXAMPLE_P_M_Y.
name: paper-nakashima
units: SI

layout:
  L1: 0.176      # 176 mm, distance between fingers 0 and 1
  L2_min: 0.048  # 48 mm, fingers 0-3 at q1 = 0
  L2_max: 0.158  # 158 mm, fingers 0-3 at q1 = q1_max = 0.110 m

# Where tau_max comes from (checked against every finger's tau_max by load_hand).
# INFERRED reading (ERRATA): "maximum torques 1.4 and 0.3 N·m" are the motor torques of joints
# 1-4 (RSF-5A) and joint 5 (RSF-3A); joint-side limit = motors x reduction x motor torque:
#   tau2 = 1 x 2 x 1.4 = 2.8 N·m, tau3 = 2 x 4 x 1.4 = 11.2 N·m (two motors), tau4 = 1 x 4 x 1.4 = 5.6 N·m.
# Joint 5 (rack and pinion, 1:4): f5 = 4 x 0.3 N·m / r. The pinion radius r is not given:
# INFERRED r = 10 mm (a typical small module-0.5 pinion), so f5 = 120 N.
# (Joint 1, ball screw of 1 mm pitch, is not force-limited here: q1 is set before the grasp.)
drives:
  motor_torque_joints_1_to_4: 1.4
  motor_torque_joint_5: 0.3
  motors_joints_2_to_4: [1, 2, 1]
  reduction_joints_2_to_4: [2, 4, 4]
  reduction_joint_5: 4
  pinion_radius_joint_5: 0.010
  ball_screw_pitch_joint_1: 0.001

# Per finger, in order 0..3. Joint vectors are (q1, q2, q3, q4, q5): q1, q5 in m, q2..q4 in rad.
# Limits (paper, deg -> rad):
#   q1: 0..0.110 m for fingers 0, 1 (the text prints "q_i5", errata item 5); fingers 2, 3 have
#       no first joint: q1 fixed at 0.
#   q2: -26..90 deg (fingers 0, 2), -90..26 deg (fingers 1, 3).
#   q3: NOT GIVEN. INFERRED -120..120 deg for all fingers (see bench/search_hand_layout.py: it
#       does not bind for the example grasps; a wider range adds no margin there).
#   q4: -94..139 deg (fingers 0, 2), -139..94 deg (fingers 1, 3).
#   q5: -0.054..0 m.  |q3 + q4| <= pi/2 (q34_max).
# theta_bar (constraint (2), Z5·n >= cos theta_bar): NOT GIVEN. INFERRED 40 deg, the smallest
#   round value that reaches all four contacts of Example 1 AND of Example 3's initial
#   configuration (q_s = 0) with margin. From bench/search_hand_layout.py: Example 1 alone needs
#   about 22 deg, Example 3's initial pose alone about 34 deg (at q_s = 0 its fingers 0/3 are
#   48 mm apart; its contacts fit best about 84 mm apart), both with one layout about 37 deg.
# base_origin: INFERRED by bench/search_hand_layout.py: the q2 axis of finger 0 at
#   (X, Z) = (18, -50) mm, the others from L1 and L2_min. Margins left there (tightest first):
#   Example 3 finger 3 tilt 36.6 of 40 deg, Example 3 finger 1 q5 3.7 mm from -54 mm, Example 1
#   finger 3 q5 4.0 mm; every other slack >= 4.7 deg / mm. (The best unrounded origin, (17.5, -50),
#   gives 3.9.) The Sigma_h origin is therefore not the hand centre: that is where the
#   printed object positions put it.
# link_com: centres of mass of links 3, 4, 5 in their own frames (paper: (X3c, Y3c),
#   (X4c, Y4c), X5c; unprinted coordinates are 0). link_mass: m3, m4, m5.
# Collision geometry (issue 18). NOT IN THE PAPER: the paper gives the link lengths, masses and
# centres of mass, never a width. INFERRED, chosen as realistic for links of this length and
# these motors (RSF-5A/RSF-3A geared motors are 16-20 mm across; the joint-5 rack a few mm):
#   link_radius: capsule radii [m] of the four segments of jaxgrasp.finger_links, in order
#     link 2 (the q1 slide to the joint-3 axis, Z12 long): 12 mm (houses the joint-2/3 drives),
#     link 3 (joint 3 to joint 4, X34/Y34): 10 mm,
#     links 4-5 (joint 4 to the end of the extending link 5, q5bar = X45 + q5): 8 mm,
#     pad holder (end of link 5 to the pad, the Y45/Z45 offsets): 5 mm.
#   pad_radius: the pad, a disc of this radius [m] at the contact facing Z5 (10 mm, urethane).
#     The pad touches the part: the hand within pad_patch of the contact is its contact patch and
#     is exempt from the part clearance (not from the floor's).
#   pad_patch: 15 mm, the distance from the contact within which the hand may touch the part:
#     the pad disc (10 mm) and the end of the pad holder that carries it. The holder leaves the
#     pad at 60 deg to the pad plane (Y45 = 24 mm along Z5, Z45 = 13.9 mm across), so on a flat
#     face it is 15 sin 60 - 5 = 8 mm clear at the patch boundary; at the largest pad tilt
#     (theta_bar = 40 deg, toward the holder) 15 sin 20 - 5 = 0.1 mm: such grasps are dropped.
#   base_box: the finger's base (the joint-2 housing on the q1 carriage) as a box in Sigma_i0 at
#     q1 = 0, [centre, half sizes] [m]; it moves with q1 along z_b. 40 x 30 x 40 mm about the base.
# palm: the palm as a box in Sigma_h, [centre, half sizes] [m]: 230 x 50 x 250 mm above the base
#   plane (Y_h from -60 to -10 mm), covering the four bases and the q1 travel of fingers 0 and 1.
palm: [[0.049, -0.035, 0.038], [0.115, 0.025, 0.125]]

# nominal_joints: the hand's nominal grasp posture; the centroid of its four pad points (FK) is
#   the hand's working point (jaxgrasp.kinematics.working_point), where the batch centres its
#   contact candidates. These are the joints of the paper's Example 3 initial grasp (q_s = 0,
#   contacts A-D; the IK branches its force LP picks), a posture the paper's hand is known to
#   reach, every joint inside its range (tightest: finger 1 q5, 3.7 mm from -54 mm). Working
#   point: (-1.0, 299.5, 61.75) mm in Sigma_h. tests/test_kinematics.py checks both.
fingers:
  - # finger 0 (contact A)
    Z12: 0.062
    X34: 0.0615
    Y34: 0.024
    X45: 0.220
    Y45: -0.024
    Z45: -0.0139
    pad_sign: -1
    q_lower: [0.0, -0.4537856055185257, -2.0943951023931953, -1.6406094968746698, -0.054]
    q_upper: [0.110, 1.5707963267948966, 2.0943951023931953, 2.426007660272118, 0.0]
    q34_max: 1.5707963267948966
    tau_max: [2.8, 11.2, 5.6, 120.0]
    theta_bar: 0.6981317007977318
    base_rotation: [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    base_origin: [0.018, 0.0, -0.050]
    link_mass: [0.408, 0.073, 0.081]
    link_com: [[0.022, 0.0105, 0.0], [0.0297, 0.0059, 0.0], [-0.124, 0.0, 0.0]]
    link_radius: [0.012, 0.010, 0.008, 0.005]
    pad_radius: 0.010
    pad_patch: 0.015
    base_box: [[0.0, 0.0, 0.0], [0.020, 0.015, 0.020]]
    nominal_joints: [0.0, -0.13365558427806112, -0.6587938017786812, 0.6788480439620488, -0.047268429837267756]
  - # finger 1 (contact B)
    Z12: 0.062
    X34: 0.0615
    Y34: -0.024
    X45: 0.220
    Y45: 0.024
    Z45: -0.0139
    pad_sign: 1
    q_lower: [0.0, -1.5707963267948966, -2.0943951023931953, -2.426007660272118, -0.054]
    q_upper: [0.110, 0.4537856055185257, 2.0943951023931953, 1.6406094968746698, 0.0]
    q34_max: 1.5707963267948966
    tau_max: [2.8, 11.2, 5.6, 120.0]
    theta_bar: 0.6981317007977318
    base_rotation: [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    base_origin: [0.018, 0.0, 0.126]
    link_mass: [0.408, 0.073, 0.081]
    link_com: [[0.022, -0.0105, 0.0], [0.0297, -0.0059, 0.0], [-0.124, 0.0, 0.0]]
    link_radius: [0.012, 0.010, 0.008, 0.005]
    pad_radius: 0.010
    pad_patch: 0.015
    base_box: [[0.0, 0.0, 0.0], [0.020, 0.015, 0.020]]
    nominal_joints: [0.0, -0.40606412810426606, -0.07429542263114292, 0.008133747341273923, -0.050264253347695464]
  - # finger 2 (contact C)
    Z12: 0.062
    X34: 0.0615
    Y34: 0.024
    X45: 0.220
    Y45: -0.024
    Z45: -0.0139
    pad_sign: -1
    q_lower: [0.0, -0.4537856055185257, -2.0943951023931953, -1.6406094968746698, -0.054]
    q_upper: [0.0, 1.5707963267948966, 2.0943951023931953, 2.426007660272118, 0.0]
    q34_max: 1.5707963267948966
    tau_max: [2.8, 11.2, 5.6, 120.0]
    theta_bar: 0.6981317007977318
    base_rotation: [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    base_origin: [-0.030, 0.0, 0.126]
    link_mass: [0.408, 0.073, 0.081]
    link_com: [[0.022, 0.0105, 0.0], [0.0297, 0.0059, 0.0], [-0.124, 0.0, 0.0]]
    link_radius: [0.012, 0.010, 0.008, 0.005]
    pad_radius: 0.010
    pad_patch: 0.015
    base_box: [[0.0, 0.0, 0.0], [0.020, 0.015, 0.020]]
    nominal_joints: [0.0, 0.6749213816542619, -0.37203884183933866, 0.49370650097073576, -0.04815955768727326]
  - # finger 3 (contact D)
    Z12: 0.062
    X34: 0.0615
    Y34: -0.024
    X45: 0.220
    Y45: 0.024
    Z45: -0.0139
    pad_sign: 1
    q_lower: [0.0, -1.5707963267948966, -2.0943951023931953, -2.426007660272118, -0.054]
    q_upper: [0.0, 0.4537856055185257, 2.0943951023931953, 1.6406094968746698, 0.0]
    q34_max: 1.5707963267948966
    tau_max: [2.8, 11.2, 5.6, 120.0]
    theta_bar: 0.6981317007977318
    base_rotation: [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    base_origin: [-0.030, 0.0, -0.050]
    link_mass: [0.408, 0.073, 0.081]
    link_com: [[0.022, -0.0105, 0.0], [0.0297, -0.0059, 0.0], [-0.124, 0.0, 0.0]]
    link_radius: [0.012, 0.010, 0.008, 0.005]
    pad_radius: 0.010
    pad_patch: 0.015
    base_box: [[0.0, 0.0, 0.0], [0.020, 0.015, 0.020]]
    nominal_joints: [0.0, -0.08226672950493841, 0.9746114039448972, -0.9870842770813665, -0.031175877300070653]
