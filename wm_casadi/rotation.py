"""Finite rotations of the drum in CasADi SX: Rodrigues formula and IFB 1-2-3 kinematics.

The drum (tub) orientation is the rotation matrix (MODEL.md section 2)

    C = R(u3, theta3) R(u2, theta2) R(u1, theta1),
    R(n, phi) = cos(phi) I + sin(phi) [n]x + (1 - cos(phi)) n n^T,

rotations about the *inertial* axes 1, then 2, then 3 ("IFB 1-2-3"); C maps
drum-frame components to inertial (F0) components.

The angular velocity is not hand-coded: it is read off the skew-symmetric
matrix [omega]x = dC/dt C^T with dC/dt = sum_i dC/dtheta_i * theta_i_dot formed
by forward-mode AD (``ca.jtimes``). The angular acceleration is the total time
derivative of that expression by the chain rule in (q, q', q''). Everything is
in F0 components, the frame in which the equations of motion are balanced.
"""
from __future__ import annotations

import casadi as ca

#: inertial basis vectors u1 (drum axis), u2 (lateral), u3 (vertical up)
U1 = ca.DM([1.0, 0.0, 0.0])
U2 = ca.DM([0.0, 1.0, 0.0])
U3 = ca.DM([0.0, 0.0, 1.0])


def skew(v) -> ca.SX:
    """Cross-product matrix [v]x (3 x 3) with [v]x w = v x w.

    Parameters
    ----------
    v : ca.SX or ca.DM, shape (3, 1)
        Vector in any unit.
    """
    v = ca.SX(v)
    z = ca.SX(0)
    return ca.vertcat(
        ca.horzcat(z, -v[2], v[1]),
        ca.horzcat(v[2], z, -v[0]),
        ca.horzcat(-v[1], v[0], z),
    )


def vee(W) -> ca.SX:
    """Vector of the skew-symmetric part of a 3 x 3 matrix (inverse of :func:`skew`).

    Uses the antisymmetric part (W - W^T)/2: symbolically dC/dt C^T is only
    skew up to trigonometric identities that SX does not simplify, so averaging
    the two mirrored entries keeps the result exact for exact inputs and
    symmetric in round-off.
    """
    W = ca.SX(W)
    return 0.5 * ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1])


def rodrigues(n, phi) -> ca.SX:
    """Rotation matrix R(n, phi) by the Rodrigues formula.

    Parameters
    ----------
    n : array_like or ca.DM/SX, shape (3, 1)
        Unit rotation axis (dimensionless); not normalised here.
    phi : ca.SX or float
        Rotation angle, rad (right-handed about ``n``).

    Returns
    -------
    ca.SX, shape (3, 3)
    """
    n = ca.SX(ca.DM(n)) if not isinstance(n, ca.SX) else n
    phi = ca.SX(phi)
    return (ca.cos(phi) * ca.SX.eye(3) + ca.sin(phi) * skew(n)
            + (1.0 - ca.cos(phi)) * ca.mtimes(n, n.T))


def rotation_matrix(theta) -> ca.SX:
    """Drum orientation C = R(u3, theta3) R(u2, theta2) R(u1, theta1) (IFB 1-2-3).

    Parameters
    ----------
    theta : ca.SX, shape (3, 1)
        Angles (theta1, theta2, theta3) about the inertial axes u1, u2, u3, rad.

    Returns
    -------
    ca.SX, shape (3, 3)
        Maps drum-frame components to F0 components.
    """
    theta = ca.SX(theta)
    return ca.mtimes([rodrigues(U3, theta[2]), rodrigues(U2, theta[1]), rodrigues(U1, theta[0])])


def rotation_rate(C, theta, theta_dot) -> ca.SX:
    """dC/dt = sum_i dC/dtheta_i theta_i_dot by forward-mode AD, 1/s (3 x 3)."""
    Cd = ca.jtimes(ca.vec(C), theta, theta_dot)
    return ca.reshape(Cd, 3, 3)


def angular_velocity(C, theta, theta_dot) -> ca.SX:
    """Angular velocity omega in F0 (rad/s) from [omega]x = dC/dt C^T.

    Parameters
    ----------
    C : ca.SX, shape (3, 3)
        Rotation matrix as an expression of ``theta``.
    theta, theta_dot : ca.SX, shape (3, 1)
        Angle symbols (rad) and their rates (rad/s).
    """
    return vee(ca.mtimes(rotation_rate(C, theta, theta_dot), C.T))


def time_derivative(expr, q, qd, qdd) -> ca.SX:
    """Total time derivative of ``expr(q, qd)`` by the chain rule: d/dq * qd + d/dqd * qdd."""
    return ca.jtimes(expr, q, qd) + ca.jtimes(expr, qd, qdd)


def kinematics(theta, theta_dot, theta_ddot):
    """Orientation, angular velocity and angular acceleration of the drum, all in F0.

    Parameters
    ----------
    theta, theta_dot, theta_ddot : ca.SX, shape (3, 1)
        Angle symbols (rad), rates (rad/s) and accelerations (rad/s^2). They
        must be pure symbols (``theta`` and ``theta_dot`` are differentiated by).

    Returns
    -------
    C : ca.SX (3, 3)
        Rotation matrix (drum frame -> F0).
    omega : ca.SX (3, 1)
        Angular velocity, rad/s.
    alpha : ca.SX (3, 1)
        Angular acceleration d omega / dt, rad/s^2.
    """
    C = rotation_matrix(theta)
    omega = angular_velocity(C, theta, theta_dot)
    alpha = time_derivative(omega, theta, theta_dot, theta_ddot)
    return C, omega, alpha


def kinematics_function(name: str = "drum_kinematics") -> ca.Function:
    """Numeric helper: Function (theta, theta_dot, theta_ddot) -> (C, omega, alpha)."""
    th = ca.SX.sym("theta", 3)
    thd = ca.SX.sym("theta_dot", 3)
    thdd = ca.SX.sym("theta_ddot", 3)
    C, om, al = kinematics(th, thd, thdd)
    return ca.Function(name, [th, thd, thdd], [C, om, al],
                       ["theta", "theta_dot", "theta_ddot"], ["C", "omega", "alpha"])
