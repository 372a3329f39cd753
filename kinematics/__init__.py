"""Linkage kinematics: joint angles to the handle's position and back, the Jacobian, forces to
joint torques by its transpose, and the workspace a linkage's joints and motors give (SPEC §11).

Pure math on plain floats and numpy, no I/O, no clocks; it imports nothing of ours but
``ebsm.vec3``. ``linkage`` holds the interface every linkage implements, ``delta`` the rotary
delta (Falcon, omega.3), ``direct`` one motor per Cartesian axis, ``workspace`` what the
config check derives (workspace radius, peak force, rated stiffness, handle damping and mass).
"""
