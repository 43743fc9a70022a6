# arm2d_6: a planar two-joint human arm (shoulder, elbow) with six muscles, the arm of
# Katayama & Kawato (1993, Biol Cybern 69:353) and Li & Todorov (2004, "Iterative linear
# quadratic regulator design for nonlinear biological movement systems", ICINCO 2004).
#
# Plane and gravity: as in those models, the arm moves in a HORIZONTAL plane, supported: here
# the world x-z plane (x lateral, to the right; z forward; the shoulder at the origin), so
# gravity (along y, out of the plane) does no work and is off. Joint angles: q_shoulder from the
# lateral x axis towards z (forward, horizontal flexion), q_elbow the flexion of the forearm
# relative to the upper arm (0 = straight); both joints turn about -y, so positive = flexion.
#
# Segments (Li & Todorov 2004; the same values appear in public implementations of their arm): upper arm
# l1 = 0.30 m, m1 = 1.4 kg, centre of mass s1 = 0.11 m from the shoulder, I1 = 0.025 kg m^2;
# forearm + hand l2 = 0.33 m, m2 = 1.0 kg, s2 = 0.16 m, I2 = 0.045 kg m^2. Their dynamics use
# I1, I2 about the joints (M11 = I1 + I2 + m2 l1^2 + 2 m2 l1 s2 cos q2): the inertias below
# are about the centres of mass, I - m s^2 (URDF convention): 0.025 - 1.4 * 0.11^2 = 0.00806
# and 0.045 - 1.0 * 0.16^2 = 0.0194 kg m^2. Joint friction: the diagonal of their
# B = [[0.05, 0.025], [0.025, 0.05]] N m s/rad (the off-diagonal coupling is not modelled).
#
# Muscles (Li & Todorov 2004), in this file's order: shoulder flexor, shoulder extensor, elbow
# flexor, elbow extensor, bi-articular flexor, bi-articular extensor. Their moment arms are
# constant: shoulder [2.0, -2.0, 0, 0, 1.5, -2.0] cm, elbow [0, 0, 2.0, -2.0, 2.0, -1.5] cm;
# F_max = 31.8 N/cm^2 x PCSA [18, 14, 22, 12, 5, 10] cm^2 = [572, 445, 700, 382, 159, 318] N,
# used here unchanged (moment arms and PCSA as recalled from the paper, not re-checked against
# its text while writing this file). Each muscle wraps over the joint(s) it crosses: a
# wrapping cylinder centred on the joint (shoulder: on the world; elbow: on the upper arm)
# whose radius is the published moment arm, flexors going round it with side +1, extensors
# with side -1 (paths.py: with these joints about -y, side +1 gives r = +radius). The
# attachments sit where every path stays on its cylinders over the whole joint range (a
# pulley model, not anatomical origins: the world origins lie 3 cm from the shoulder centre,
# behind or medial to it, the humeral ones on the shaft, the forearm insertions 3-3.5 cm from the
# elbow centre; the bi-articular muscles pass a via point at mid-humerus), so the moment arms
# are exactly the published constants everywhere inside the limits (test/test_skeleton_
# model.py checks it on a grid); each path keeps >= 0.1 rad of contact where it is shortest.
# Muscle law: the project's linear (ArtiSynth LinearAxialMuscle) model, a spring whose zero-
# force length l_0 and full-force length l_max bracket each path's length range over the
# joint limits (l_0 = L_min - (L_max - L_min) / 4, l_max = L_max + (L_max - L_min) / 4, values
# rounded to 0.1 mm), so tension rises with stretch everywhere: a held excitation pulls the
# arm to an equilibrium posture (the one the static-optimisation baseline aims for), stable
# (joint stiffness sum_i k_i r_i r_i^T, positive: constant moment arms add no geometric term).
# Passive fraction 0.05. Muscle damping: the linear law has no force-velocity relation, so
# its linearisation is added (muscles.py, activation_damping): T += (d_m + d_a F_max (a + p_f))
# dL/dt. d_a = 3 s/m is the slope of Hill's relation at zero speed per unit of isometric
# force, (1 + 1/k) / v_max with k = 0.25 and v_max = 10 optimal lengths/s (Zajac 1989),
# l_opt ~ 0.15 m: 5 / 1.5 m/s = 3.3 s/m, rounded. It scales with the activation as the
# linear law's stiffness F_max (a + p_f) / (l_max - l_0) does, so strongly and weakly
# excited arms relax at comparable rates; with a constant d_m alone (the best of 200-1200
# N s/m: 600) no value settles every held excitation within an episode: weakly excited
# arms creep, strongly excited ones ring (docs/SKELETON.md, "Held excitations"). d_m = 100
# N s/m is kept as the passive tissues' viscosity (0.04 N m s/rad per muscle at r = 2 cm):
# at near-zero activation the activation term alone leaves the arm underdamped. Chosen from
# d_m 0-400, d_a 0.5-4 by bench/bench_arm_constant.py.
#
# Start posture (every episode, with zero velocity and zero excitation): 'rest', the posture
# where the passive forces balance (computed at load: shoulder 0.714 rad, elbow 1.697 rad, the
# hand 42 cm in front of the shoulder; a stable equilibrium, reached from anywhere in the
# workspace), so a zero excitation leaves the arm still, as in the point-mass envs.
# Targets: the hand at joint angles uniform in the workspace ranges below.
#
# Joint limits: shoulder [-0.5, 2.3] rad (30 deg of horizontal extension behind the frontal
# plane to 132 deg of horizontal flexion), elbow [0, 2.6] rad (straight to 149 deg of
# flexion), within the human ranges (horizontal abduction ~45 deg, adduction ~130-135 deg from
# lateral; elbow flexion ~145-150 deg).
name: arm2d_6
description: planar 2-joint arm (Li & Todorov 2004), 6 muscles wrapping the joints, plane x-z
plane: xz
gravity: false
bodies:
  - name: upper_arm
    mass: 1.4
    center_of_mass: [0.11, 0.0, 0.0]
    inertia: [0.0008, 0.00806, 0.00806]       # about the COM; ixx (along the bone) nominal
    shape: {type: capsule, length: 0.30, radius: 0.04, axis: x}
  - name: forearm
    mass: 1.0
    center_of_mass: [0.16, 0.0, 0.0]
    inertia: [0.0005, 0.0194, 0.0194]
    shape: {type: capsule, length: 0.33, radius: 0.03, axis: x}
joints:
  - name: shoulder
    type: revolute
    parent: world
    child: upper_arm
    origin: [0.0, 0.0, 0.0]
    axis: [0.0, -1.0, 0.0]
    limits: [-0.5, 2.3]
    damping: 0.05
  - name: elbow
    type: revolute
    parent: upper_arm
    child: forearm
    origin: [0.30, 0.0, 0.0]
    axis: [0.0, -1.0, 0.0]
    limits: [0.0, 2.6]
    damping: 0.05
muscle_defaults: {model: linear, passive_fraction: 0.05, damping: 100.0,
                  activation_damping: 3.0}
muscles:
  - name: shoulder_flexor          # pectoralis major / anterior deltoid
    max_force: 572.0
    rest_length: 0.1287
    max_length: 0.2127
    path:
      - {body: world, position: [-0.0020, 0.0, -0.0299]}
      - {wrap: {body: world, position: [0.0, 0.0, 0.0], radius: 0.020, side: 1}}
      - {body: upper_arm, position: [0.12, 0.0, 0.0]}
  - name: shoulder_extensor        # posterior deltoid
    max_force: 445.0
    rest_length: 0.1287
    max_length: 0.2127
    path:
      - {body: world, position: [-0.0287, 0.0, -0.0088]}
      - {wrap: {body: world, position: [0.0, 0.0, 0.0], radius: 0.020, side: -1}}
      - {body: upper_arm, position: [0.12, 0.0, 0.0]}
  - name: elbow_flexor             # brachialis / brachioradialis
    max_force: 700.0
    rest_length: 0.1568
    max_length: 0.2348
    path:
      - {body: upper_arm, position: [0.16, 0.0, 0.012]}
      - {wrap: {body: upper_arm, position: [0.30, 0.0, 0.0], radius: 0.020, side: 1}}
      - {body: forearm, position: [-0.0157, 0.0, -0.0313]}
  - name: elbow_extensor           # triceps lateral / medial heads
    max_force: 382.0
    rest_length: 0.1507
    max_length: 0.2287
    path:
      - {body: upper_arm, position: [0.16, 0.0, -0.015]}
      - {wrap: {body: upper_arm, position: [0.30, 0.0, 0.0], radius: 0.020, side: -1}}
      - {body: forearm, position: [0.0236, 0.0, -0.0185]}
  - name: biarticular_flexor       # biceps brachii
    max_force: 159.0
    rest_length: 0.3336
    max_length: 0.4746
    path:
      - {body: world, position: [0.0085, 0.0, -0.0288]}
      - {wrap: {body: world, position: [0.0, 0.0, 0.0], radius: 0.015, side: 1}}
      - {body: upper_arm, position: [0.15, 0.0, 0.012]}
      - {wrap: {body: upper_arm, position: [0.30, 0.0, 0.0], radius: 0.020, side: 1}}
      - {body: forearm, position: [-0.0158, 0.0, -0.0312]}
  - name: biarticular_extensor     # triceps long head
    max_force: 318.0
    rest_length: 0.3270
    max_length: 0.4695
    path:
      - {body: world, position: [-0.0295, 0.0, -0.0055]}
      - {wrap: {body: world, position: [0.0, 0.0, 0.0], radius: 0.020, side: -1}}
      - {body: upper_arm, position: [0.15, 0.0, -0.012]}
      - {wrap: {body: upper_arm, position: [0.30, 0.0, 0.0], radius: 0.015, side: -1}}
      - {body: forearm, position: [0.0271, 0.0, -0.0129]}
end_effector: {name: hand, body: forearm, position: [0.33, 0.0, 0.0]}
initial_posture: rest
workspace:
  joints: {shoulder: [0.2, 1.6], elbow: [0.4, 2.0]}
control_period: 0.02
substep: 0.005
max_episode_steps: 200        # 4 s: the static-optimisation baseline settles within it (docs/SKELETON.md)
success_threshold: 0.005
success_reward: 5.0
activation_dynamics: false
