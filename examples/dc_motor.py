"""An armature-controlled DC motor, declared Modelica-style.

    J w' = K i - b w          (rotor)
    L i' = V - R i - K w      (armature circuit)

`robofmu export examples/dc_motor.py --out out/dc` writes out/dc/dc_motor.fmu.  Its response to a
voltage step is known in closed form (tests/test_model.py checks the FMU against it).
"""
from robofmu.codegen.model import Model


def dc_motor() -> Model:
    m = Model("dc_motor", "armature-controlled DC motor: J w' = K i - b w, L i' = V - R i - K w",
              integrator="rk4", substeps=1)
    J = m.parameter("J", 0.01, unit="kg.m2", min=0.0, description="rotor inertia", tunable=True)
    b = m.parameter("b", 0.1, unit="N.m.s/rad", min=0.0, description="viscous friction", tunable=True)
    K = m.parameter("K", 0.01, unit="N.m/A", min=0.0, description="motor constant (torque and back-emf)", tunable=True)
    R = m.parameter("R", 1.0, unit="Ohm", min=0.0, description="armature resistance", tunable=True)
    L = m.parameter("L", 0.5, unit="H", min=0.0, description="armature inductance", tunable=True)
    w0 = m.parameter("w0", 0.0, unit="rad/s", description="initial rotor speed")
    i0 = m.parameter("i0", 0.0, unit="A", description="initial armature current")
    V = m.input("V", 0.0, unit="V", description="armature voltage")
    w = m.state("w", w0, unit="rad/s", description="rotor speed")
    i = m.state("i", i0, unit="A", description="armature current")
    m.der(w, (K * i - b * w) / J)
    m.der(i, (V - R * i - K * w) / L)
    m.output("w", w, unit="rad/s", description="rotor speed")
    m.output("i", i, unit="A", description="armature current")
    return m
