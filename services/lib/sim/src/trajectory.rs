//! The sensor's motion: the prism's path in frame T and the orientation of frame S.

use serde::{Deserialize, Serialize};
use tspose_model::Pose;
use tspose_model::nalgebra::Vector3;

/// The prism's path (rotations are about the prism, so they do not move it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Trajectory {
    Static {
        position_m: [f64; 3],
    },
    /// Constant velocity from `start_m` at scene time 0.
    Line {
        start_m: [f64; 3],
        velocity_m_s: [f64; 3],
    },
    /// A horizontal circle about `center_m` at constant speed (positive: clockwise seen from above,
    /// i.e. from X towards Y, like Hz).
    Circle {
        center_m: [f64; 3],
        radius_m: f64,
        speed_m_s: f64,
        #[serde(default)]
        start_angle_deg: f64,
    },
    /// Constant velocity from `start_m` at scene time 0 until `brake_at_s`, then a constant
    /// deceleration along the velocity to rest, held from then on.
    Braking {
        start_m: [f64; 3],
        velocity_m_s: [f64; 3],
        brake_at_s: f64,
        deceleration_m_s2: f64,
    },
    /// A natural cubic spline through timed points (acceleration continuous, none at the end
    /// points), at constant velocity before the first and after the last.
    Waypoints {
        points: Vec<Waypoint>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub t_s: f64,
    pub position_m: [f64; 3],
}

/// Sinusoids superimposed on the orientation: `offset + amplitude·sin(2π f t + phase)`.
/// Yaw is relative to the line of sight (the sensor faces the station's beam).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Oscillation {
    pub roll: Sinusoid,
    pub pitch: Sinusoid,
    pub yaw: Sinusoid,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sinusoid {
    pub offset_deg: f64,
    pub amplitude_deg: f64,
    pub frequency_hz: f64,
    pub phase_deg: f64,
}

impl Sinusoid {
    fn value_rad(&self, t_s: f64) -> f64 {
        let w = std::f64::consts::TAU * self.frequency_hz;
        (self.offset_deg + self.amplitude_deg * (w * t_s + self.phase_deg.to_radians()).sin()).to_radians()
    }
}

/// Position, velocity and acceleration of the prism at one instant, and the pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthState {
    pub pose: Pose,
    pub velocity_m_s: Vector3<f64>,
    pub acceleration_m_s2: Vector3<f64>,
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

impl Trajectory {
    /// Position, velocity, acceleration at scene time `t_s`.
    pub fn kinematics(&self, t_s: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        match self {
            Self::Static { position_m } => (v3(*position_m), Vector3::zeros(), Vector3::zeros()),
            Self::Line {
                start_m,
                velocity_m_s,
            } => {
                let v = v3(*velocity_m_s);
                (v3(*start_m) + v * t_s, v, Vector3::zeros())
            }
            Self::Circle {
                center_m,
                radius_m,
                speed_m_s,
                start_angle_deg,
            } => {
                let w = speed_m_s / radius_m;
                let a = start_angle_deg.to_radians() + w * t_s;
                let (s, c) = a.sin_cos();
                let p = v3(*center_m) + *radius_m * Vector3::new(c, s, 0.0);
                let v = radius_m * w * Vector3::new(-s, c, 0.0);
                let acc = -radius_m * w * w * Vector3::new(c, s, 0.0);
                (p, v, acc)
            }
            Self::Braking {
                start_m,
                velocity_m_s,
                brake_at_s,
                deceleration_m_s2,
            } => braking(
                v3(*start_m),
                v3(*velocity_m_s),
                *brake_at_s,
                *deceleration_m_s2,
                t_s,
            ),
            Self::Waypoints { points } => natural_spline(points, t_s),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let finite = |a: &[f64]| a.iter().all(|v| v.is_finite());
        match self {
            Self::Static { position_m } if !finite(position_m) => Err("position_m must be finite".into()),
            Self::Line {
                start_m,
                velocity_m_s,
            } if !finite(start_m) || !finite(velocity_m_s) => {
                Err("start_m and velocity_m_s must be finite".into())
            }
            Self::Circle {
                radius_m,
                speed_m_s,
                center_m,
                start_angle_deg,
            } => {
                if !(*radius_m > 0.0)
                    || !finite(center_m)
                    || !speed_m_s.is_finite()
                    || !start_angle_deg.is_finite()
                {
                    Err("circle needs a positive radius_m and finite centre, speed and angle".into())
                } else {
                    Ok(())
                }
            }
            Self::Braking {
                start_m,
                velocity_m_s,
                brake_at_s,
                deceleration_m_s2,
            } => {
                if !finite(start_m) || !finite(velocity_m_s) || !brake_at_s.is_finite() {
                    Err("braking needs finite start_m, velocity_m_s and brake_at_s".into())
                } else if !(*deceleration_m_s2 > 0.0 && deceleration_m_s2.is_finite()) {
                    Err("braking needs a positive deceleration_m_s2".into())
                } else {
                    Ok(())
                }
            }
            Self::Waypoints { points } => {
                if points.len() < 2 {
                    return Err("waypoints need at least two points".into());
                }
                if points.windows(2).any(|w| !(w[1].t_s > w[0].t_s))
                    || !points.iter().all(|p| finite(&p.position_m))
                {
                    return Err("waypoint times must increase and positions be finite".into());
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// Cruise at `v`, brake at `d` from `brake_at_s` until rest, then hold.
fn braking(
    start: Vector3<f64>,
    v: Vector3<f64>,
    brake_at_s: f64,
    d: f64,
    t_s: f64,
) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    if t_s <= brake_at_s {
        return (start + v * t_s, v, Vector3::zeros());
    }
    let at_brake = start + v * brake_at_s;
    let speed = v.norm();
    if speed == 0.0 {
        return (at_brake, Vector3::zeros(), Vector3::zeros());
    }
    let dir = v / speed;
    let stop_after_s = speed / d;
    let tau = t_s - brake_at_s;
    if tau >= stop_after_s {
        return (
            at_brake + dir * (speed * speed / (2.0 * d)),
            Vector3::zeros(),
            Vector3::zeros(),
        );
    }
    (
        at_brake + v * tau - dir * (0.5 * d * tau * tau),
        v - dir * (d * tau),
        -dir * d,
    )
}

/// The natural cubic spline through the points at `t_s`: second derivatives M from the
/// tridiagonal system h₋·M₋ + 2(h₋ + h₊)·M + h₊·M₊ = 6·(Δ₊/h₊ − Δ₋/h₋), M = 0 at the ends
/// (Thomas algorithm), so that the acceleration is continuous; a straight line continues it
/// beyond the ends.
fn natural_spline(points: &[Waypoint], t_s: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let n = points.len();
    let y = |k: usize| v3(points[k].position_m);
    if n == 0 {
        return (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
    }
    if n == 1 {
        return (y(0), Vector3::zeros(), Vector3::zeros());
    }
    let h = |k: usize| points[k + 1].t_s - points[k].t_s;
    let slope = |k: usize| (y(k + 1) - y(k)) / h(k);
    // Forward sweep over the interior points 1..n−1, then back-substitution.
    let mut diag = vec![0.0; n];
    let mut rhs = vec![Vector3::zeros(); n];
    for k in 1..n - 1 {
        let lower = h(k - 1);
        let mut d = 2.0 * (h(k - 1) + h(k));
        let mut r = 6.0 * (slope(k) - slope(k - 1));
        if k > 1 {
            let w = lower / diag[k - 1];
            d -= w * h(k - 1);
            r -= rhs[k - 1] * w;
        }
        diag[k] = d;
        rhs[k] = r;
    }
    let mut m = vec![Vector3::zeros(); n];
    for k in (1..n - 1).rev() {
        m[k] = (rhs[k] - m[k + 1] * h(k)) / diag[k];
    }
    let velocity_at = |k: usize, after: bool| {
        if after {
            slope(k) - h(k) * (2.0 * m[k] + m[k + 1]) / 6.0
        } else {
            slope(k - 1) + h(k - 1) * (m[k - 1] + 2.0 * m[k]) / 6.0
        }
    };
    let (first, last) = (points[0].t_s, points[n - 1].t_s);
    if t_s <= first {
        let v = velocity_at(0, true);
        return (y(0) + v * (t_s - first), v, Vector3::zeros());
    }
    if t_s >= last {
        let v = velocity_at(n - 1, false);
        return (y(n - 1) + v * (t_s - last), v, Vector3::zeros());
    }
    let i = points.partition_point(|p| p.t_s <= t_s) - 1;
    let hi = h(i);
    let (u, w) = ((points[i + 1].t_s - t_s) / hi, (t_s - points[i].t_s) / hi);
    let (m0, m1) = (m[i], m[i + 1]);
    let p = y(i) * u + y(i + 1) * w + (m0 * (u * u * u - u) + m1 * (w * w * w - w)) * (hi * hi / 6.0);
    let v = slope(i) + (m1 * (3.0 * w * w - 1.0) - m0 * (3.0 * u * u - 1.0)) * (hi / 6.0);
    let a = m0 * u + m1 * w;
    (p, v, a)
}

/// The true state at scene time `t_s`: the sensor faces the station (yaw = the line of sight's
/// azimuth) plus the oscillation.
pub fn truth_at(trajectory: &Trajectory, oscillation: &Oscillation, t_s: f64) -> TruthState {
    let (p, v, a) = trajectory.kinematics(t_s);
    let line_of_sight_yaw = p.y.atan2(p.x);
    TruthState {
        pose: Pose {
            position_m: p,
            roll_rad: oscillation.roll.value_rad(t_s),
            pitch_rad: oscillation.pitch.value_rad(t_s),
            yaw_rad: tspose_model::wrap_pi(line_of_sight_yaw + oscillation.yaw.value_rad(t_s)),
        },
        velocity_m_s: v,
        acceleration_m_s2: a,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numeric(traj: &Trajectory, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let h = 1e-4;
        let (pm, _, _) = traj.kinematics(t - h);
        let (p0, _, _) = traj.kinematics(t);
        let (pp, _, _) = traj.kinematics(t + h);
        ((pp - pm) / (2.0 * h), (pp - 2.0 * p0 + pm) / (h * h))
    }

    #[test]
    fn derivatives_are_consistent() {
        let trajectories = [
            Trajectory::Line {
                start_m: [12.0, 0.0, 0.0],
                velocity_m_s: [1.0, 0.2, 0.0],
            },
            Trajectory::Circle {
                center_m: [0.0, 0.0, 0.5],
                radius_m: 30.0,
                speed_m_s: 3.0,
                start_angle_deg: 10.0,
            },
            Trajectory::Braking {
                start_m: [12.0, 0.0, 0.3],
                velocity_m_s: [2.0, 0.0, 0.0],
                brake_at_s: 1.0,
                deceleration_m_s2: 0.5,
            },
            Trajectory::Waypoints {
                points: vec![
                    Waypoint {
                        t_s: 0.0,
                        position_m: [10.0, 0.0, 0.0],
                    },
                    Waypoint {
                        t_s: 2.0,
                        position_m: [12.0, 1.0, 0.0],
                    },
                    Waypoint {
                        t_s: 5.0,
                        position_m: [15.0, -1.0, 0.5],
                    },
                    Waypoint {
                        t_s: 6.0,
                        position_m: [16.0, 0.0, 0.5],
                    },
                ],
            },
        ];
        for traj in &trajectories {
            for t in [0.7, 1.3, 3.1, 5.5] {
                let (_, v, a) = traj.kinematics(t);
                let (vn, an) = numeric(traj, t);
                assert!((v - vn).norm() < 1e-6, "{traj:?} v at {t}: {v} vs {vn}");
                assert!((a - an).norm() < 1e-3, "{traj:?} a at {t}: {a} vs {an}");
            }
        }
    }

    #[test]
    fn circle_has_centripetal_acceleration() {
        let c = Trajectory::Circle {
            center_m: [0.0; 3],
            radius_m: 30.0,
            speed_m_s: 3.0,
            start_angle_deg: 0.0,
        };
        let (_, v, a) = c.kinematics(2.0);
        assert!((v.norm() - 3.0).abs() < 1e-12 && (a.norm() - 0.3).abs() < 1e-12);
    }

    #[test]
    fn braking_stops_where_and_when_expected() {
        let b = Trajectory::Braking {
            start_m: [12.0, 0.0, 0.3],
            velocity_m_s: [2.0, 0.0, 0.0],
            brake_at_s: 4.0,
            deceleration_m_s2: 0.5,
        };
        assert!(b.validate().is_ok());
        let (p, v, a) = b.kinematics(3.0);
        assert!((p - Vector3::new(18.0, 0.0, 0.3)).norm() < 1e-12 && (v.x - 2.0).abs() < 1e-12);
        assert_eq!(a, Vector3::zeros());
        let (_, v, a) = b.kinematics(6.0);
        assert!((v.x - 1.0).abs() < 1e-12 && (a.x + 0.5).abs() < 1e-12);
        // 4 s of braking from 2 m/s: 4 m beyond (20, 0, 0.3), at rest from t = 8 s.
        let rest = Vector3::new(24.0, 0.0, 0.3);
        for t in [8.0, 8.0 + 1e-9, 30.0] {
            let (p, v, a) = b.kinematics(t);
            assert!((p - rest).norm() < 1e-9 && v.norm() < 1e-8 && (t == 8.0 || a == Vector3::zeros()));
        }
        let (p, _, _) = b.kinematics(8.0 - 1e-6);
        assert!((p - rest).norm() < 1e-9, "continuous at the stop");
        for (bad, what) in [(0.0, "deceleration"), (f64::NAN, "deceleration")] {
            let t = Trajectory::Braking {
                start_m: [0.0; 3],
                velocity_m_s: [1.0, 0.0, 0.0],
                brake_at_s: 1.0,
                deceleration_m_s2: bad,
            };
            assert!(t.validate().unwrap_err().contains(what));
        }
        let still = Trajectory::Braking {
            start_m: [5.0, 0.0, 0.0],
            velocity_m_s: [0.0; 3],
            brake_at_s: 0.0,
            deceleration_m_s2: 1.0,
        };
        assert_eq!(still.kinematics(3.0).0, Vector3::new(5.0, 0.0, 0.0));
    }

    #[test]
    fn waypoints_pass_through_points() {
        let w = Trajectory::Waypoints {
            points: vec![
                Waypoint {
                    t_s: 0.0,
                    position_m: [10.0, 0.0, 0.0],
                },
                Waypoint {
                    t_s: 2.0,
                    position_m: [12.0, 1.0, 0.0],
                },
                Waypoint {
                    t_s: 4.0,
                    position_m: [13.0, 0.0, 0.0],
                },
            ],
        };
        assert!((w.kinematics(2.0).0 - Vector3::new(12.0, 1.0, 0.0)).norm() < 1e-12);
        assert!((w.kinematics(4.0).0 - Vector3::new(13.0, 0.0, 0.0)).norm() < 1e-12);
        // Beyond the ends, straight on at the end's velocity.
        for (t, end) in [(9.0, 4.0), (-3.0, 0.0)] {
            let (p, v, a) = w.kinematics(t);
            let (p_end, v_end, _) = w.kinematics(end);
            assert!((p - (p_end + v_end * (t - end))).norm() < 1e-12 && v == v_end && a == Vector3::zeros());
        }
        assert!(w.validate().is_ok());
        let bad = Trajectory::Waypoints {
            points: vec![Waypoint {
                t_s: 0.0,
                position_m: [0.0; 3],
            }],
        };
        assert!(bad.validate().is_err());
    }

    fn waypoints(times: &[f64], position: impl Fn(f64) -> [f64; 3]) -> Trajectory {
        Trajectory::Waypoints {
            points: times
                .iter()
                .map(|&t_s| Waypoint {
                    t_s,
                    position_m: position(t_s),
                })
                .collect(),
        }
    }

    #[test]
    fn waypoints_on_a_circle_give_its_centripetal_acceleration_without_steps() {
        // 3 m/s on 30 m every 0.1 s: the Catmull-Rom Hermite curve put a 10 Hz sawtooth of
        // ±0.0045 m/s² across the path into it (0.026° of tilt), and ±19 m/s² at its ends.
        let times: Vec<f64> = (0..=60).map(|k| k as f64 * 0.1).collect();
        let w = waypoints(&times, |t| {
            let (s, c) = (0.1 * t).sin_cos();
            [30.0 * c, 30.0 * s, 0.3]
        });
        let mut t = 1.5;
        while t < 4.5 {
            let (_, v, a) = w.kinematics(t);
            let centripetal = -0.3 * Vector3::new((0.1 * t).cos(), (0.1 * t).sin(), 0.0);
            assert!((a - centripetal).norm() < 2e-5, "a at {t}: {a} vs {centripetal}");
            assert!((v.norm() - 3.0).abs() < 1e-6, "speed at {t}");
            t += 0.0137;
        }
    }

    proptest::proptest! {
        #[test]
        fn waypoints_pass_through_their_points_with_continuous_acceleration(
            steps in proptest::collection::vec((0.05f64..2.0, -5.0f64..5.0, -5.0f64..5.0, -1.0f64..1.0), 2..12),
        ) {
            let mut t = 0.0;
            let mut points = Vec::new();
            for (dt, x, y, z) in steps {
                t += dt;
                points.push(Waypoint { t_s: t, position_m: [x, y, z] });
            }
            let w = Trajectory::Waypoints { points: points.clone() };
            proptest::prop_assert!(w.validate().is_ok());
            let eps = 1e-9;
            for (k, p) in points.iter().enumerate() {
                let (at, _, _) = w.kinematics(p.t_s);
                proptest::prop_assert!((at - v3(p.position_m)).norm() < 1e-9, "point {k}");
                let (p0, v0, a0) = w.kinematics(p.t_s - eps);
                let (p1, v1, a1) = w.kinematics(p.t_s + eps);
                let step = |x: Vector3<f64>, y: Vector3<f64>| (x - y).norm() / (1.0 + x.norm().max(y.norm()));
                proptest::prop_assert!(step(p0, p1) < 1e-6 && step(v0, v1) < 1e-6, "point {k}");
                // The acceleration changes across the point by no more than the jerk on either
                // side makes it change over as long.
                let (_, _, a00) = w.kinematics(p.t_s - 2.0 * eps);
                let (_, _, a11) = w.kinematics(p.t_s + 2.0 * eps);
                let across = (a1 - a0).norm();
                let beside = (a11 - a1).norm() + (a0 - a00).norm();
                proptest::prop_assert!(across <= 2.0 * beside + 1e-9, "a steps at point {k}: {a0} {a1}");
            }
        }
    }

    #[test]
    fn sensor_faces_the_station() {
        let s = Trajectory::Static {
            position_m: [0.0, 20.0, 0.0],
        };
        let t = truth_at(&s, &Oscillation::default(), 0.0);
        assert!((t.pose.yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }
}
