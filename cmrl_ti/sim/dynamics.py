"""Point-mass quadrotor dynamics and swept collision checks, batched in one Taichi kernel per control step.

Model (one control step of ``dt = 1 / control_hz``, split into ``substeps`` physics steps):

- The command is an acceleration in the yaw-aligned body frame plus a yaw rate, already scaled to physical
  units. It is rotated to the world frame with the yaw of the current substep.
- The actual acceleration follows the command through a first-order lag ``a' = (a_cmd - a) / tau``. Within a
  substep the command is constant, so position, velocity and acceleration are integrated in closed form
  (exact for piecewise-constant commands): with ``q = exp(-h / tau)``,
  ``a1 = c + (a0 - c) q``, ``v1 = v0 + c h + (a0 - c) tau (1 - q)``,
  ``p1 = p0 + v0 h + c h^2 / 2 + (a0 - c) tau (h - tau (1 - q))``.
- Roll and pitch follow the thrust direction ``a + g`` at the given yaw (differential flatness of a
  quadrotor), ``R = Rz(yaw) Ry(pitch) Rx(roll)``; the body angular velocity is obtained from the Euler-angle
  rates over the control step.

Events, checked on every substep segment, the earliest one ending the step (ties: collision, then exceed,
then arrival):

- collision: the body sphere swept along the segment touches a cylinder (segment-to-axis distance in the
  horizontal plane below ``r_cyl + r_body``), so a 1 cm pole cannot be tunnelled through at any speed;
- exceed: below the minimum altitude, or the body sphere touching a wall or the ceiling;
- arrival: within ``arrive_radius_m`` of the goal;
- divergence: a non-finite value or a speed above ``max_speed_mps``.
The state is left at the end of the substep where the first event happened.
"""

# No `from __future__ import annotations`: Taichi reads kernel annotations as live objects.
import taichi as ti

from .ti_funcs import wrap_angle

EVENT_NONE = 0
EVENT_COLLISION = 1
EVENT_EXCEED = 2
EVENT_ARRIVE = 3
EVENT_DIVERGED = 4
EVENT_NAMES = {EVENT_NONE: "none", EVENT_COLLISION: "collision", EVENT_EXCEED: "exceed",
               EVENT_ARRIVE: "arrive", EVENT_DIVERGED: "diverged"}



@ti.func
def _finite(x):
    """Exponent bits not all ones: neither inf nor NaN (a bit test survives fast-math, ``x == x`` does not)."""
    return (ti.bit_cast(x, ti.i32) & 0x7F800000) != 0x7F800000


@ti.func
def _segment_axis_dist2(px, py, qx, qy, cx, cy):
    """Squared horizontal distance from the point (cx, cy) to the segment p-q."""
    sx, sy = qx - px, qy - py
    wx, wy = cx - px, cy - py
    ss = sx * sx + sy * sy
    t = 0.0
    if ss > 1e-12:
        t = ti.min(ti.max((wx * sx + wy * sy) / ss, 0.0), 1.0)
    ex, ey = wx - t * sx, wy - t * sy
    return ex * ex + ey * ey


@ti.kernel
def step_kernel(
    pos_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    vel_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    acc_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    euler_rad: ti.types.ndarray(dtype=ti.f32, ndim=2),
    omega_b: ti.types.ndarray(dtype=ti.f32, ndim=2),
    lag_s: ti.types.ndarray(dtype=ti.f32, ndim=1),
    cmd: ti.types.ndarray(dtype=ti.f32, ndim=2),
    goal_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    pool_cyl: ti.types.ndarray(dtype=ti.f32, ndim=3),
    pool_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    env_scene: ti.types.ndarray(dtype=ti.i32, ndim=1),
    traj: ti.types.ndarray(dtype=ti.f32, ndim=3),
    event: ti.types.ndarray(dtype=ti.i32, ndim=1),
    path_m: ti.types.ndarray(dtype=ti.f32, ndim=1),
    substeps: ti.i32, dt_sub: ti.f32, gravity: ti.f32, body_r: ti.f32, arrive_r: ti.f32, max_speed: ti.f32,
    room_min_x: ti.f32, room_min_y: ti.f32, min_alt: ti.f32,
    room_max_x: ti.f32, room_max_y: ti.f32, room_max_z: ti.f32,
):
    """Advance every environment one control step. ``cmd`` is ``[a_x, a_y, a_z, yaw_rate]`` in physical units
    (m/s^2 in the yaw frame, rad/s). ``traj`` is scratch of shape (N, substeps + 1, 10):
    position, velocity, acceleration, yaw after each substep.
    """
    for e in range(pos_w.shape[0]):
        # --- integrate all substeps, keeping the states ---------------------------------------------------------
        px, py, pz = pos_w[e, 0], pos_w[e, 1], pos_w[e, 2]
        vx, vy, vz = vel_w[e, 0], vel_w[e, 1], vel_w[e, 2]
        ax, ay, az = acc_w[e, 0], acc_w[e, 1], acc_w[e, 2]
        yaw0 = euler_rad[e, 2]
        yaw = yaw0
        tau = lag_s[e]
        q = ti.exp(-dt_sub / tau)
        k1 = tau * (1.0 - q)                 # velocity gain of the lag transient
        k2 = tau * (dt_sub - tau * (1.0 - q))  # position gain of the lag transient
        h = dt_sub
        traj[e, 0, 0], traj[e, 0, 1], traj[e, 0, 2] = px, py, pz
        traj[e, 0, 3], traj[e, 0, 4], traj[e, 0, 5] = vx, vy, vz
        traj[e, 0, 6], traj[e, 0, 7], traj[e, 0, 8] = ax, ay, az
        traj[e, 0, 9] = yaw
        for k in range(substeps):
            cs, sn = ti.cos(yaw), ti.sin(yaw)
            cx = cs * cmd[e, 0] - sn * cmd[e, 1]
            cy = sn * cmd[e, 0] + cs * cmd[e, 1]
            cz = cmd[e, 2]
            dax, day, daz = ax - cx, ay - cy, az - cz
            px += vx * h + 0.5 * cx * h * h + dax * k2
            py += vy * h + 0.5 * cy * h * h + day * k2
            pz += vz * h + 0.5 * cz * h * h + daz * k2
            vx += cx * h + dax * k1
            vy += cy * h + day * k1
            vz += cz * h + daz * k1
            ax, ay, az = cx + dax * q, cy + day * q, cz + daz * q
            yaw = wrap_angle(yaw + cmd[e, 3] * h)
            traj[e, k + 1, 0], traj[e, k + 1, 1], traj[e, k + 1, 2] = px, py, pz
            traj[e, k + 1, 3], traj[e, k + 1, 4], traj[e, k + 1, 5] = vx, vy, vz
            traj[e, k + 1, 6], traj[e, k + 1, 7], traj[e, k + 1, 8] = ax, ay, az
            traj[e, k + 1, 9] = yaw
        # --- earliest event per kind -------------------------------------------------------------------------------
        never = substeps + 1
        first_div = never
        first_exc = never
        first_arr = never
        for k in range(1, substeps + 1):
            tx, ty, tz = traj[e, k, 0], traj[e, k, 1], traj[e, k, 2]
            sp2 = traj[e, k, 3] ** 2 + traj[e, k, 4] ** 2 + traj[e, k, 5] ** 2
            finite = _finite(tx) and _finite(ty) and _finite(tz) and _finite(sp2)
            if first_div == never and (not finite or sp2 > max_speed * max_speed):
                first_div = k
            if first_exc == never and (tz < min_alt or tz + body_r > room_max_z or tx - body_r < room_min_x
                                       or tx + body_r > room_max_x or ty - body_r < room_min_y
                                       or ty + body_r > room_max_y):
                first_exc = k
            gx, gy, gz = tx - goal_w[e, 0], ty - goal_w[e, 1], tz - goal_w[e, 2]
            if first_arr == never and gx * gx + gy * gy + gz * gz < arrive_r * arrive_r:
                first_arr = k
        # Collision: prefilter cylinders against the step's bounding circle, then test each substep segment.
        first_col = never
        s = env_scene[e]
        bx = 0.5 * (traj[e, 0, 0] + px)
        by = 0.5 * (traj[e, 0, 1] + py)
        reach = 0.0
        for k in range(substeps + 1):
            reach = ti.max(reach, ti.sqrt((traj[e, k, 0] - bx) ** 2 + (traj[e, k, 1] - by) ** 2))
        for c in range(pool_count[s]):
            ccx, ccy, rc = pool_cyl[s, c, 0], pool_cyl[s, c, 1], pool_cyl[s, c, 2]
            lim = rc + body_r
            if (ccx - bx) ** 2 + (ccy - by) ** 2 <= (lim + reach) ** 2:
                for k in range(1, substeps + 1):
                    if k < first_col:
                        d2 = _segment_axis_dist2(traj[e, k - 1, 0], traj[e, k - 1, 1], traj[e, k, 0], traj[e, k, 1],
                                                 ccx, ccy)
                        if d2 < lim * lim:
                            first_col = k
        # --- resolve: the earliest event ends the step --------------------------------------------------------------
        ev = EVENT_NONE
        kend = substeps
        if first_div < never:
            ev, kend = EVENT_DIVERGED, first_div
        if first_col < never and first_col <= kend:
            ev, kend = EVENT_COLLISION, first_col
        if first_exc < never and (first_exc < kend or (first_exc == kend and ev == EVENT_NONE)):
            ev, kend = EVENT_EXCEED, first_exc
        if first_arr < never and (first_arr < kend or (first_arr == kend and ev == EVENT_NONE)):
            ev, kend = EVENT_ARRIVE, first_arr
        event[e] = ev
        length = 0.0
        for k in range(1, substeps + 1):
            if k <= kend:
                length += ti.sqrt((traj[e, k, 0] - traj[e, k - 1, 0]) ** 2 + (traj[e, k, 1] - traj[e, k - 1, 1]) ** 2
                                  + (traj[e, k, 2] - traj[e, k - 1, 2]) ** 2)
        if ev != EVENT_DIVERGED:
            path_m[e] += length
            for a in ti.static(range(3)):
                pos_w[e, a] = traj[e, kend, a]
                vel_w[e, a] = traj[e, kend, 3 + a]
                acc_w[e, a] = traj[e, kend, 6 + a]
            yaw1 = traj[e, kend, 9]
            # Attitude from the thrust direction f = a + g expressed in the yaw frame.
            cs, sn = ti.cos(yaw1), ti.sin(yaw1)
            fx = cs * acc_w[e, 0] + sn * acc_w[e, 1]
            fy = -sn * acc_w[e, 0] + cs * acc_w[e, 1]
            fz = acc_w[e, 2] + gravity
            pitch1 = ti.atan2(fx, fz)
            roll1 = ti.atan2(-fy, ti.sqrt(fx * fx + fz * fz))
            # Body rates from Euler-angle rates over the elapsed time (ZYX kinematics).
            elapsed = dt_sub * ti.cast(ti.max(kend, 1), ti.f32)
            droll = (roll1 - euler_rad[e, 0]) / elapsed
            dpitch = (pitch1 - euler_rad[e, 1]) / elapsed
            dyaw = wrap_angle(yaw1 - yaw0) / elapsed
            sr, cr = ti.sin(roll1), ti.cos(roll1)
            sp, cp = ti.sin(pitch1), ti.cos(pitch1)
            omega_b[e, 0] = droll - dyaw * sp
            omega_b[e, 1] = dpitch * cr + dyaw * cp * sr
            omega_b[e, 2] = -dpitch * sr + dyaw * cp * cr
            euler_rad[e, 0], euler_rad[e, 1], euler_rad[e, 2] = roll1, pitch1, yaw1
