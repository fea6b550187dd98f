"""The two UAV models of the world, as shapes in their body frame (x forward, y left, z up).

The target is a dark quadrotor about 0.45 m across: body, battery, four arms,
four motors, four rotor disks, landing gear (skids and legs). The distractor
has the same size and outline (four arms, rotor disks at the same radius, so
it looks alike in XYZ) but a white dome body, red round arms, light rotors, a
camera gimbal and plain legs instead of skids (so it looks different in RGB).
"""

from __future__ import annotations

import numpy as np

from fusion_data.preprocess.geometry import rot_z
from fusion_data.synth.shapes import Material, Shape

#: Distance from the body centre to each motor axis (m).
MOTOR_RADIUS = 0.165
#: Radius of a rotor disk (m): 2 * (0.165 + 0.065) = 0.46 m across.
ROTOR_RADIUS = 0.065

_ROT_Y_90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # local z -> x

TARGET_MATERIALS = {
    "body": Material((0.035, 0.035, 0.04), 6, "noise", 0.05, specular=0.6),
    "battery": Material((0.05, 0.05, 0.055), 8, specular=0.3),
    "arm": Material((0.06, 0.06, 0.065), 7, "noise", 0.02, specular=0.4),
    "motor": Material((0.12, 0.12, 0.13), 20, specular=0.8),
    "rotor": Material((0.04, 0.04, 0.045), 5),
    "gear": Material((0.05, 0.05, 0.05), 6),
}

DISTRACTOR_MATERIALS = {
    "body": Material((0.82, 0.82, 0.8), 60, specular=0.5),
    "arm": Material((0.7, 0.08, 0.06), 25, "stripes", 0.03, specular=0.3),
    "motor": Material((0.75, 0.75, 0.72), 45),
    "rotor": Material((0.6, 0.62, 0.65), 35),
    "gimbal": Material((0.03, 0.03, 0.03), 5, specular=0.7),
    "leg": Material((0.85, 0.85, 0.82), 55),
}


def _diagonals() -> list[float]:
    """Arm headings of an X-configuration quadrotor."""
    return [np.pi / 4 + k * np.pi / 2 for k in range(4)]


def target_quadrotor() -> list[Shape]:
    """The dark target quadrotor."""
    m = TARGET_MATERIALS
    shapes = [
        Shape("box", (0.075, 0.055, 0.03), m["body"]),
        Shape("box", (0.06, 0.035, 0.018), m["battery"], t=(0.0, 0.0, 0.048)),
    ]
    for a in _diagonals():
        c, s = np.cos(a), np.sin(a)
        shapes.append(Shape("box", (MOTOR_RADIUS / 2, 0.01, 0.008), m["arm"], R=rot_z(a),
                            t=(c * MOTOR_RADIUS / 2, s * MOTOR_RADIUS / 2, 0.0)))
        shapes.append(Shape("cylinder", (0.016, 0.016, 0.014), m["motor"],
                            t=(c * MOTOR_RADIUS, s * MOTOR_RADIUS, 0.02)))
        shapes.append(Shape("cylinder", (ROTOR_RADIUS, ROTOR_RADIUS, 0.003), m["rotor"],
                            t=(c * MOTOR_RADIUS, s * MOTOR_RADIUS, 0.037)))
    for side in (-1.0, 1.0):
        shapes.append(Shape("box", (0.09, 0.006, 0.006), m["gear"], t=(0.0, side * 0.07, -0.115)))
        for fwd in (-1.0, 1.0):
            shapes.append(Shape("box", (0.005, 0.005, 0.042), m["gear"], t=(fwd * 0.05, side * 0.07, -0.07)))
    return shapes


def distractor_quadrotor() -> list[Shape]:
    """The white and red distractor quadrotor: same outline, different look."""
    m = DISTRACTOR_MATERIALS
    shapes = [
        Shape("ellipsoid", (0.095, 0.07, 0.05), m["body"], t=(0.0, 0.0, 0.01)),
        Shape("box", (0.025, 0.025, 0.02), m["gimbal"], t=(0.06, 0.0, -0.055)),
    ]
    for a in _diagonals():
        c, s = np.cos(a), np.sin(a)
        shapes.append(Shape("cylinder", (0.012, 0.012, MOTOR_RADIUS / 2), m["arm"], R=rot_z(a) @ _ROT_Y_90,
                            t=(c * MOTOR_RADIUS / 2, s * MOTOR_RADIUS / 2, 0.0)))
        shapes.append(Shape("cylinder", (0.018, 0.018, 0.014), m["motor"],
                            t=(c * MOTOR_RADIUS, s * MOTOR_RADIUS, 0.02)))
        shapes.append(Shape("cylinder", (ROTOR_RADIUS + 0.005, ROTOR_RADIUS + 0.005, 0.003), m["rotor"],
                            t=(c * MOTOR_RADIUS, s * MOTOR_RADIUS, 0.037)))
        shapes.append(Shape("cylinder", (0.006, 0.006, 0.05), m["leg"],
                            t=(c * 0.085, s * 0.085, -0.08)))
    return shapes


def model(name: str) -> list[Shape]:
    """Shapes of the UAV called ``target`` or ``distractor``."""
    return {"target": target_quadrotor, "distractor": distractor_quadrotor}[name]()
