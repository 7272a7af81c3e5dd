#!/usr/bin/env python3
"""Independent reference implementation of the measurement model of Gao et al. 2016
(Meas. Sci. Technol. 27 125103), written from the paper and DESIGN.md without the Rust
code, in plain Python (no numpy). Used by tests/pose_cli.rs to check `tspose pose`.

usage: gao2016_model.py CAL.toml OBS.csv  > POSES.csv
"""
import csv
import math
import sys
import tomllib


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def matvec(a, v):
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def euler_eq5(rx, ry, rz):
    """R = Rz(rz) Ry(ry) Rx(rx), radians (eq 5)."""
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    Rx = [[1, 0, 0], [0, cx, -sx], [0, sx, cx]]
    Ry = [[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]
    Rz = [[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]
    return matmul(Rz, matmul(Ry, Rx))


def undistort(xd, yd, k1, k2):
    """Inverse of eq 2 by fixed-point iteration x = x' / (1 + k1 r^2 + k2 r^4)."""
    x, y = xd, yd
    for _ in range(200):
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2
        nx, ny = xd / f, yd / f
        if abs(nx - x) < 1e-15 and abs(ny - y) < 1e-15:
            return nx, ny
        x, y = nx, ny
    return None


def solve(row, cal):
    cam, mount = cal["camera"], cal["camera_to_sensor"]
    rng = math.radians(cal.get("inclinometer", {}).get("range_deg", 15.0))
    hz, v, d, eta, theta, u, vv = row
    if not all(math.isfinite(x) for x in row):
        return "non_finite_input", None
    if d <= 0:
        return "invalid_distance", None
    t = [d * math.sin(v) * math.cos(hz), d * math.sin(v) * math.sin(hz), d * math.cos(v)]
    if abs(eta) > rng or abs(theta) > rng:
        return "tilt_out_of_range", None
    s = math.sin(theta) / math.cos(eta)
    if abs(s) > 1:
        return "tilt_out_of_range", None
    pitch, roll = eta, math.asin(s)  # eq 6
    w, h = cam["width_px"], cam["height_px"]
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= vv <= h - 0.5):
        return "beam_outside_fov", None
    xd = (u - cam["u0_px"]) / cam["ax_px"]
    yd = (vv - cam["v0_px"]) / cam["ay_px"]
    und = undistort(xd, yd, cam["k1"], cam["k2"])
    if und is None:
        return "no_convergence", None
    x, y = und
    n = math.sqrt(x * x + y * y + 1)
    cv = [x / n, y / n, 1 / n]
    rsc = euler_eq5(*(math.radians(mount[k]) for k in ("theta_x_deg", "theta_y_deg", "theta_z_deg")))
    lev = euler_eq5(roll, pitch, 0.0)  # Ry(beta) Rx(gamma)
    p = matvec(lev, matvec(rsc, cv))  # eq 9
    tv = [c / d for c in t]
    yaw = math.atan2(p[0] * tv[1] - p[1] * tv[0], p[0] * tv[0] + p[1] * tv[1])  # eq 10
    return "ok", (t[0], t[1], t[2], roll, pitch, yaw)


def main():
    with open(sys.argv[1], "rb") as f:
        cal = tomllib.load(f)
    out = csv.writer(sys.stdout, lineterminator="\n")
    out.writerow(["t_ns", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "status"])
    with open(sys.argv[2], newline="") as f:
        reader = csv.reader(f)
        next(reader)
        for rec in reader:
            status, pose = solve([float(x) for x in rec[1:]], cal)
            vals = [repr(c) for c in pose] if pose else ["nan"] * 6
            out.writerow([rec[0], *vals, status])


if __name__ == "__main__":
    main()
