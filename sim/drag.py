"""Air resistance: the drag of water drops, from mist droplets to flattened raindrops.

A small drop is a sphere; a large one flattens into an oblate shape whose drag is higher, so
that it falls slower than a rigid sphere of its size (Gunn & Kinzer 1949: a 4 mm drop falls at
8.83 m/s where a sphere's drag gives 9.9). The law, with U the speed relative to the air,
Re = rho_a U D / mu and the air Weber number We = rho_a U^2 D / sigma:

    F = 0.5 rho_a Cd (pi D^2 / 4) U^2,   Cd = Cd_sphere(Re) * shape(We)
    Cd_sphere = 24 / Re (1 + 0.15 Re^0.681) + 0.407 / (1 + 8710 / Re)     (Brown & Lawler 2003)
    shape     = min(1 + 0.027 We^1.65, 3.632)

Brown & Lawler's single correlation follows the standard drag curve of a sphere to Re 2e5
(Stokes drag below Re 1, so mist settles at the Stokes speed). The shape factor is a fit of
this law's terminal speeds to Gunn & Kinzer's table for 1-5.8 mm drops; it stays below 1.03
for We < 0.5 (drops under ~1.2 mm at terminal speed), and is capped at the 3.632 of a drop
flattened into a disc (Liu & Reitz 1993). With it every size of Gunn & Kinzer's table from
0.2 to 5.8 mm falls within 4 % of the measured speed.
"""

from __future__ import annotations

import numpy as np

from sim.spec import PhysicsSpec

#: Coefficient and exponent of the deformation factor 1 + a We^b, fitted to Gunn & Kinzer (1949).
SHAPE_COEFFICIENT = 0.027
SHAPE_EXPONENT = 1.65
#: Drag of a drop flattened into a disc, relative to a sphere (Liu & Reitz 1993).
DISC_FACTOR = 3.632


def drag_coefficient(reynolds: np.ndarray, weber: np.ndarray) -> np.ndarray:
    """Cd of water drops at ``reynolds`` (> 0) and air Weber number ``weber``."""
    sphere = 24.0 / reynolds * (1.0 + 0.15 * reynolds**0.681) + 0.407 / (1.0 + 8710.0 / reynolds)
    return sphere * shape_factor(weber)


def shape_factor(weber: np.ndarray) -> np.ndarray:
    """Cd of a deformed drop over Cd of a sphere, at air Weber number ``weber`` (on the diameter)."""
    return np.minimum(1.0 + SHAPE_COEFFICIENT * weber**SHAPE_EXPONENT, DISC_FACTOR)


def drag_rate(radius: np.ndarray, mass: np.ndarray, relative_velocity: np.ndarray, physics: PhysicsSpec) -> np.ndarray:
    """(N,) 1/s: lambda such that the drag acceleration is -lambda (v - u).

    lambda = F / (m U). Written so that U = 0 is the finite Stokes limit 3 pi mu D / m:
    F / U = [3 pi mu D (1 + 0.15 Re^0.681) + 0.5 rho_a (pi D^2 / 4) U 0.407 Re / (Re + 8710)] shape.
    Shapes: radius, mass (N,) m, kg; relative_velocity (N, 3) m/s.
    """
    speed = np.sqrt(np.einsum("ij,ij->i", relative_velocity, relative_velocity))
    diameter = 2.0 * radius
    reynolds = physics.air_density * speed * diameter / physics.air_viscosity
    weber = physics.air_density * speed * speed * diameter / physics.surface_tension
    viscous = 3.0 * np.pi * physics.air_viscosity * diameter * (1.0 + 0.15 * reynolds**0.681)
    inertial = 0.5 * physics.air_density * np.pi * radius * radius * speed * (0.407 * reynolds / (reynolds + 8710.0))
    return (viscous + inertial) * shape_factor(weber) / mass
