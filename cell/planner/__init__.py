"""Motion generation for the xArm7: instruction -> checked, timed joint trajectories.

robot.py      limits, FK, seeded IK, home configuration (Robot, Limits, home_q)
grasps.py     the 8 grasps of a block at its centre (feasible_grasps)
motion.py     collision checking (CollisionChecker) and paths (MotionPlanner, PlannerSettings)
timing.py     Ruckig timing and the per-sample gate (time_path, validate, Trajectory)
pick_place.py fetch -> close -> transfer -> release -> lift -> home (PickPlacePlanner, PlanResult)
failures.py   the named failures (Failure, PlanFailure)
kinematics.py the DH model the URDF is generated from
"""
