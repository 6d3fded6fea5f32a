"""Camera path of the ``synthetic-room`` dataset: one long, smooth trajectory that explores the room zone by zone.

The room is split along its long (x) axis into zones A (x fraction ~0.2), B (~0.5) and C (~0.8). In order:

1. a ground robot (camera at ~0.4 m, nodding between -8 and +12 deg) circles zone A's centre looking outwards
   at the +y, -x and -y walls and the furniture in front of them (low, obstructed views under tables);
2. it is lifted to handheld height (~1.5 m) on the way to zone B, looking down at the floor on the -y side;
3. handheld, it half-circles zone B looking outwards from the -y wall over -x (zone A's upper walls and
   ceiling) to the +y wall, alternately up at the ceiling (+40 deg) and down at floor and furniture (-45 deg);
4. it walks on to zone C (looking at the +y side), sweeps +y wall -> +x wall -> -y wall, and last looks back
   -x, down and up, at the floor and ceiling between zones B and C;
5. it is lowered to ground height and sweeps -y -> +x -> +y at 0.4 m.

Transfers between zones look sideways at the nearest wall; zones A and B never look towards +x.

Split into N contiguous chunks, the agents therefore see different parts of the room (for N = 3: zone A from
the ground and the lift / zone B handheld and the walk to C / zone C handheld and from the ground), with overlaps
where views reach into the neighbouring zone. Frames are spaced at equal "effort" sqrt(|dp|^2 + (KAPPA dangle)^2)
along the curve, so translation and rotation per frame are bounded.
Poses depend only on the room size and the frame count (not on the scene seed).
"""

from __future__ import annotations

import numpy as np

from udon_common.lazy import lazy

interpolate = lazy("scipy.interpolate")  # PCHIP, only when a path is built (SyntheticRoom caches its poses)

KAPPA = 0.5  # metres of effort per radian of rotation (1 rad of turning costs as much as 0.5 m of travel)
GROUND_HEIGHT = 0.4  # metres: camera height of the ground-robot segments
HANDHELD_HEIGHT = 1.5  # metres: camera height of the handheld segments (lower in rooms under 2.3 m)


def look_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """[n] angles (radians; yaw from +x towards +y, pitch up, roll about the view axis) -> [n, 3, 3] camera-to-world
    rotations with OpenCV camera axes (x right, y down, z forward) in a z-up world."""
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)  # [n, 3]
    right0 = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # fwd x up, normalised
    down0 = np.cross(fwd, right0)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right0 + s * down0, c * down0 - s * right0
    return np.stack([right, down, fwd], -1)  # columns = camera axes in world


def _effort(delta: np.ndarray) -> np.ndarray:
    """[m, 6] steps of (x, y, z, yaw, pitch, roll) -> [m] effort."""
    return np.sqrt((delta[:, :3] ** 2).sum(1) + KAPPA**2 * (delta[:, 3:] ** 2).sum(1))


class CameraPath:
    """A C1 path through waypoints (x, y, z, yaw, pitch, roll) (metres, radians), sampled at equal effort."""

    def __init__(self, waypoints: np.ndarray):
        self.waypoints = np.asarray(waypoints, dtype=np.float64)  # [K, 6]
        knots = np.concatenate([[0.0], np.cumsum(_effort(np.diff(self.waypoints, axis=0)))])  # [K] chord effort
        self._curve = interpolate.PchipInterpolator(knots, self.waypoints, axis=0)
        self._u = np.linspace(0.0, knots[-1], 200 * len(knots))  # dense curve parameter
        dense = self._curve(self._u)  # [D, 6]
        self._s = np.concatenate([[0.0], np.cumsum(_effort(np.diff(dense, axis=0)))])  # [D] effort along curve

    @property
    def effort(self) -> float:
        """Total effort of the path (metres-equivalent)."""
        return float(self._s[-1])

    def states(self, n: int) -> np.ndarray:
        """[n, 6] states at n equally spaced efforts from start to end."""
        s = np.linspace(0.0, self._s[-1], n)
        return self._curve(np.interp(s, self._s, self._u))

    def poses(self, n: int) -> np.ndarray:
        """[n, 4, 4] camera-to-world matrices (OpenCV camera axes) of n equally spaced frames."""
        q = self.states(n)
        c2w = np.tile(np.eye(4), (n, 1, 1))
        c2w[:, :3, :3] = look_rotation(q[:, 3], q[:, 4], q[:, 5])
        c2w[:, :3, 3] = q[:, :3]
        return c2w

    def positions(self, n: int = 4000) -> np.ndarray:
        """[n, 3] camera centres densely along the path (independent of any frame count)."""
        return self.states(n)[:, :3]


def room_path(size: tuple[float, float, float]) -> CameraPath:
    """The zone A (ground) -> B (handheld) -> C (handheld, then ground) exploration path of a room of ``size``
    (x length, y width, height) centred on x = y = 0 with its floor at z = 0."""
    length, width, height = size
    r = min(0.4, 0.08 * min(length, width))  # metres: radius of the circles around the zone centres
    z_lo, z_hi = GROUND_HEIGHT, min(HANDHELD_HEIGHT, height - 0.8)
    centres = {zone: np.array([(a - 0.5) * length, 0.0]) for zone, a in (("A", 0.2), ("B", 0.5), ("C", 0.8))}
    rows = []

    def around(zone: str, yaw_deg: float, z: float, pitch_deg: float, roll_deg: float = 0.0, radius: float = r):
        yaw = np.radians(yaw_deg)
        xy = centres[zone] + radius * np.array([np.cos(yaw), np.sin(yaw)])
        rows.append([xy[0], xy[1], z, yaw, np.radians(pitch_deg), np.radians(roll_deg)])

    # 1. ground robot in zone A, facing out: +y wall -> -x wall -> -y wall, nodding down (floor) and up (walls)
    for k, yaw in enumerate(range(60, 301, 30)):
        around("A", yaw, z_lo, (-8, 12)[k % 2])
    # 2. lifted to handheld height on the way to zone B, looking down at the floor on the -y side
    mid = (centres["A"] + centres["B"]) / 2
    rows.append([mid[0], -0.8 * r, (z_lo + z_hi) / 2, np.radians(285), np.radians(-30), 0.0])
    # 3. handheld around zone B, facing out: -y wall -> -x (zone A's upper walls) -> +y wall, alternately up at
    #    the ceiling and down at the floor and furniture tops
    pitches = (-45, -5, 40, -5, -45, -5, 40, -5, -45)
    for k, (yaw, pitch) in enumerate(zip(range(300, 59, -30), pitches)):
        around("B", yaw, z_hi + 0.05 * np.sin(k), pitch, 3 * np.sin(1.3 * k))
    # 4. on to zone C looking down on the +y side, then +y wall -> +x wall -> -y wall -> back at the floor and
    #    ceiling between zones B and C
    mid = (centres["B"] + centres["C"]) / 2
    rows.append([mid[0], 0.8 * r, z_hi, np.radians(80), np.radians(-30), 0.0])
    pitches = (-40, 0, 40, 0, -40, 0, 40, 0, -45, 35)
    for k, (yaw, pitch) in enumerate(zip(range(90, -181, -30), pitches)):
        around("C", yaw, z_hi + 0.05 * np.cos(k), pitch, -3 * np.sin(1.1 * k))
    # 5. lowered to ground height, sweeping -y -> +x -> +y
    for k, yaw in enumerate(range(-75, 106, 45)):
        around("C", yaw, z_lo, (12, -8)[k % 2], radius=1.3 * r)
    return CameraPath(np.array(rows))
