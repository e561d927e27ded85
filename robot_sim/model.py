"""MJCF model of the Franka Research 3 with an eye-in-hand camera, written from Franka's published data.

Kinematics: Franka's Denavit-Hartenberg table (Craig's *modified* convention), for joint i

    T_{i-1,i} = RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i)

    joint   a [m]     d [m]    alpha [rad]
      1     0         0.333     0
      2     0         0        -pi/2
      3     0         0.316     pi/2
      4     0.0825    0         pi/2
      5    -0.0825    0.384    -pi/2
      6     0         0         pi/2
      7     0.088     0         pi/2
   flange   0         0.107     0          (fixed)

Because RotX/TransX commute and RotZ/TransZ commute, each row is a MuJoCo body with
``pos = (a, -sin(alpha) d, cos(alpha) d)``, ``quat = RotX(alpha)`` and a hinge about its local z.

Limits (FR3 datasheet): joint positions, velocities, torques in ``Q_MIN``, ``Q_MAX``, ``DQ_MAX``,
``TAU_MAX``. Link masses are close to the published identified values of the arm; inertias are those
of solid cylinders around each link (plausible, not identified). Geometry is visual only: no contacts.

Camera: a site ``camera`` on the flange with OpenCV axes (x right, y down, z forward = optical axis).
The fixed flange-to-camera transform (the D435i sits off-axis on a bracket, looking along the flange z):

    p_flange_cam = CAMERA_OFFSET = (0.0, -0.06, 0.035) [m] in the flange frame,
    R_flange_cam = RotZ(CAMERA_YAW) with CAMERA_YAW = -pi/4 [rad] (the bracket follows the Franka hand,
                   which is mounted at -45 deg about the flange z).

A MuJoCo ``<camera name="eye">`` with the same origin (MuJoCo camera axes: looking along -z, y up) is
added for optional offscreen rendering (robot_sim/render.py); it carries the scenario's pinhole intrinsics
(``resolution``, ``focalpixel``, ``principalpixel``), so that its images match common/camera.py.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

# --- Franka Research 3 data ---------------------------------------------------------------------
#                a [m]     d [m]   alpha [rad]
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107  # flange offset along joint-7 z [m]
Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])  # [rad]
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])  # [rad]
DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])  # [rad/s]
DDQ_MAX = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0])  # [rad/s^2]
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # [N m]
LINK_MASS = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)  # links 1..7 [kg]
LINK_RADIUS = (0.06, 0.06, 0.06, 0.055, 0.055, 0.05, 0.045)  # visual capsule radius [m]
CAMERA_MASS = 0.2  # D435i + bracket [kg]
ARMATURE = 0.05  # reflected rotor inertia per joint [kg m^2]

CAMERA_OFFSET = (0.0, -0.06, 0.035)  # p_flange_cam [m]
CAMERA_YAW = -math.pi / 4  # R_flange_cam = RotZ(CAMERA_YAW)
TIMESTEP = 0.001  # physics step [s] (1 kHz, the FR3 control rate)
N_JOINTS = 7


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def flange_to_camera(mount: tuple[float, ...] = ()) -> np.ndarray:
    """4x4 homogeneous T_flange_cam (camera axes OpenCV).

    ``mount``: the hand-eye result (x, y, z [m], roll, pitch, yaw [deg]; R = Rz(yaw) Ry(pitch) Rx(roll),
    the scenario's ``[robot].camera_mount``); empty: the built-in D435i bracket (CAMERA_OFFSET, CAMERA_YAW)."""
    T = np.eye(4)
    if not mount:
        T[:3, :3] = rot_z(CAMERA_YAW)
        T[:3, 3] = CAMERA_OFFSET
        return T
    x, y, z, roll, pitch, yaw = (float(v) for v in mount)
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    rot_y = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    T[:3, :3] = rot_z(math.radians(yaw)) @ rot_y @ rot_x(math.radians(roll))
    T[:3, 3] = (x, y, z)
    return T


def _quat_wxyz(R: np.ndarray) -> str:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return " ".join(f"{c:.12g}" for c in q)


def _vec(v) -> str:
    return " ".join(f"{float(c):.12g}" for c in v)


def _link_geometry(i: int, child_pos: np.ndarray) -> tuple[str, np.ndarray, np.ndarray]:
    """Visual capsule from the joint origin to the next joint origin, and the link's inertia.

    Returns (geom xml, centre of mass [m], diagonal inertia [kg m^2]) in the link frame.
    """
    r = LINK_RADIUS[i]
    end = child_pos if np.linalg.norm(child_pos) > 1e-6 else np.array([0.0, 0.0, 0.05])
    length = float(np.linalg.norm(end))
    com = end / 2.0
    m = LINK_MASS[i]
    # solid cylinder of radius r and length L, axes roughly aligned (plausible, not identified)
    i_axial = 0.5 * m * r * r
    i_trans = m * (3 * r * r + length * length) / 12.0
    axis = np.argmax(np.abs(end))
    inertia = np.full(3, i_trans)
    inertia[axis] = i_axial
    geom = (
        f'<geom type="capsule" fromto="0 0 0 {_vec(end)}" size="{r}" rgba="0.92 0.92 0.92 1"/>'
        f'<geom type="cylinder" size="{r * 1.05} {r * 0.9}" rgba="0.25 0.25 0.28 1"/>'
    )
    return geom, com, inertia


def camera_attributes(intrinsics=None) -> str:
    """MJCF attributes of the ``eye`` camera: the pinhole intrinsics when given, else a 43.2 deg fovy."""
    if intrinsics is None:
        return 'fovy="43.2"'
    i = intrinsics
    return (
        # sensorsize in [m] with 1 um pixels (only the ratios matter); focal/principal in pixels
        f'resolution="{i.width} {i.height}" sensorsize="{i.width * 1e-6:.9g} {i.height * 1e-6:.9g}" '
        f'focalpixel="{i.fx:.9g} {i.fy:.9g}" '
        f'principalpixel="{i.width / 2.0 - i.cx:.9g} {i.height / 2.0 - i.cy:.9g}"'
    )


def robot_xml(camera_attrs: str = 'fovy="43.2"', mount: tuple[float, ...] = ()) -> str:
    """MJCF fragment of the arm (bodies nested under the worldbody), with camera site and camera."""
    body_pos = [np.array([a, -math.sin(al) * d, math.cos(al) * d]) for a, d, al in DH]
    flange_pos = np.array([0.0, 0.0, FLANGE_D])
    parts = [
        '<body name="base" pos="0 0 0">',
        '<inertial pos="0 0 0.08" mass="2.9" diaginertia="0.02 0.02 0.01"/>',  # link0: fixed, for display
        '<geom type="cylinder" size="0.09 0.05" pos="0 0 0.05" rgba="0.25 0.25 0.28 1"/>',
        f'<geom type="capsule" fromto="0 0 0.1 0 0 {DH[0][1] - 0.06}" size="0.065" rgba="0.92 0.92 0.92 1"/>',
    ]
    for i, (_, _, alpha) in enumerate(DH):
        child = body_pos[i + 1] if i + 1 < N_JOINTS else flange_pos
        geom, com, inertia = _link_geometry(i, child)
        j = i + 1
        parts.append(f'<body name="link{j}" pos="{_vec(body_pos[i])}" quat="{_quat_wxyz(rot_x(alpha))}">')
        parts.append(f'<inertial pos="{_vec(com)}" mass="{LINK_MASS[i]}" diaginertia="{_vec(inertia)}"/>')
        parts.append(
            f'<joint name="joint{j}" type="hinge" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" '
            f'limited="true" armature="{ARMATURE}" damping="0"/>'
        )
        parts.append(geom)
    T = flange_to_camera(mount)
    R_cv = T[:3, :3]
    R_mj = R_cv @ rot_x(math.pi)  # MuJoCo camera looks along its -z with y up
    parts.append(f'<body name="flange" pos="{_vec(flange_pos)}">')
    parts.append(
        f'<inertial pos="{_vec(T[:3, 3])}" mass="{CAMERA_MASS}" diaginertia="0.0002 0.0002 0.0002"/>'
    )
    parts.append('<site name="flange" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>')
    parts.append(f'<site name="camera" pos="{_vec(T[:3, 3])}" quat="{_quat_wxyz(R_cv)}" size="0.008"/>')
    parts.append(f'<camera name="eye" pos="{_vec(T[:3, 3])}" quat="{_quat_wxyz(R_mj)}" {camera_attrs}/>')
    parts.append(
        f'<geom type="box" size="0.045 0.0125 0.0125" pos="{_vec(T[:3, 3])}" '
        f'quat="{_quat_wxyz(R_cv)}" rgba="0.15 0.15 0.15 1"/>'
    )
    parts.append("</body>" * (N_JOINTS + 2))
    return "\n".join(parts)


def actuators_xml() -> str:
    return "\n".join(
        f'<motor name="motor{j + 1}" joint="joint{j + 1}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-TAU_MAX[j]} {TAU_MAX[j]}"/>'
        for j in range(N_JOINTS)
    )


def model_xml(
    world_bodies: str = "",
    intrinsics=None,
    assets: str = "",
    offscreen=(1280, 720),
    mount: tuple[float, ...] = (),
) -> str:
    """Complete MJCF: FR3 at the origin, a floor, and ``world_bodies`` (tags, stands) from world.py.

    ``assets``: extra <asset> children (tag textures); ``offscreen``: largest render size (w, h) [px].
    """
    return f"""<mujoco model="sightline_fr3">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual><global offwidth="{offscreen[0]}" offheight="{offscreen[1]}"/><quality shadowsize="0"/></visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.62 0.68 0.74" rgb2="0.18 0.18 0.2" width="64" height="64"/>
    {assets}
  </asset>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="0.5 0 2.5" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.01" rgba="0.55 0.55 0.52 1"/>
    {robot_xml(camera_attributes(intrinsics), mount)}
    {world_bodies}
  </worldbody>
  <actuator>
    {actuators_xml()}
  </actuator>
</mujoco>"""


def fovy_from_intrinsics(fy: float, height: int) -> float:
    """Vertical field of view [deg] of a pinhole with focal length fy [px] and height [px]."""
    return math.degrees(2.0 * math.atan(0.5 * height / fy))


def build_model(
    world_bodies: str = "",
    intrinsics=None,
    assets: str = "",
    offscreen=(1280, 720),
    mount: tuple[float, ...] = (),
) -> mujoco.MjModel:
    """Compile the MJCF model (the arm alone when ``world_bodies`` is empty).

    ``intrinsics`` (common.camera.CameraIntrinsics) sets the ``eye`` camera's pinhole model for rendering.
    """
    return mujoco.MjModel.from_xml_string(model_xml(world_bodies, intrinsics, assets, offscreen, mount))
