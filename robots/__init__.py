"""robofmu.robots: the robot application built on the general toolchain.

Arms (planar chains from a table, serial arms from URDF), their dynamics as CasADi Functions, the
paper's controllers, the trajectory and disturbance sources, all declared as robofmu Models
(robofmu.codegen.model); the build configuration that turns a TOML table into those Models; the
monolithic reference closed loop; and the paper's report (figures and metrics).
"""
