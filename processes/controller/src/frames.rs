//! Frame conversions: NED ↔ ENU, PX4 body FRD ↔ our body FLU, and GPS (WGS-84 geodetic) → ECEF →
//! local ENU around the mission's geodetic origin, with the closed-form ECEF → geodetic inverse of
//! Zhu (1994).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// WGS-84 semi-major axis, m.
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

fn wgs84_e2() -> f64 {
    WGS84_F * (2.0 - WGS84_F)
}

/// A WGS-84 geodetic point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Latitude, degrees (north positive).
    pub latitude_deg: f64,
    /// Longitude, degrees (east positive).
    pub longitude_deg: f64,
    /// Height above the ellipsoid, m (GPS altitudes above mean sea level differ by the geoid
    /// undulation, a constant over a search area: use the same datum for origin and fixes).
    pub height_m: f64,
}

/// NED vector → ENU vector (swap north/east, negate down).
pub fn ned_to_enu(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// ENU vector → NED vector (its own inverse).
pub fn enu_to_ned(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// Body rates FRD (PX4) ↔ FLU (ours): y and z flip. Its own inverse.
pub fn frd_to_flu(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

fn enu_from_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

fn frd_from_flu() -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
}

/// PX4 attitude (roll, pitch, yaw of FRD body in NED, radians) → quaternion (w, x, y, z) of the
/// FLU body in ENU (`world_from_body`).
pub fn ned_euler_to_enu_quaternion(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [f64; 4] {
    let ned_from_frd = Rotation3::from_euler_angles(roll_rad, pitch_rad, yaw_rad);
    let enu_from_flu = enu_from_ned() * ned_from_frd.matrix() * frd_from_flu();
    let q = UnitQuaternion::from_matrix(&enu_from_flu);
    [q.w, q.i, q.j, q.k]
}

/// Quaternion (w, x, y, z) of the FLU body in ENU → quaternion of the FRD body in NED, as
/// MAVLink's `SET_ATTITUDE_TARGET.q` wants it.
pub fn enu_quaternion_to_ned(q_enu_flu: [f64; 4]) -> [f64; 4] {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(q_enu_flu[0], q_enu_flu[1], q_enu_flu[2], q_enu_flu[3]));
    let m = enu_from_ned().transpose() * q.to_rotation_matrix().matrix() * frd_from_flu().transpose();
    let r = UnitQuaternion::from_matrix(&m);
    [r.w, r.i, r.j, r.k]
}

/// Geodetic → Earth-centred Earth-fixed, m.
pub fn geodetic_to_ecef(point: &Geodetic) -> [f64; 3] {
    let latitude = point.latitude_deg.to_radians();
    let longitude = point.longitude_deg.to_radians();
    let e2 = wgs84_e2();
    let (sin_lat, cos_lat) = latitude.sin_cos();
    let prime_vertical = WGS84_A_M / (1.0 - e2 * sin_lat * sin_lat).sqrt();
    [
        (prime_vertical + point.height_m) * cos_lat * longitude.cos(),
        (prime_vertical + point.height_m) * cos_lat * longitude.sin(),
        (prime_vertical * (1.0 - e2) + point.height_m) * sin_lat,
    ]
}

/// ECEF → geodetic, the closed-form solution of Zhu (1994) (exact, no iteration).
pub fn ecef_to_geodetic(ecef: [f64; 3]) -> Geodetic {
    let a = WGS84_A_M;
    let e2 = wgs84_e2();
    let b = a * (1.0 - WGS84_F);
    let [x, y, z] = ecef;
    let r = x.hypot(y);
    let ep2 = (a * a - b * b) / (b * b);
    let f = 54.0 * b * b * z * z;
    let g = r * r + (1.0 - e2) * z * z - e2 * (a * a - b * b);
    if r < 1e-9 || g.abs() < 1e-30 {
        // On the polar axis: latitude ±90°, height from the pole.
        let latitude_deg = if z >= 0.0 { 90.0 } else { -90.0 };
        return Geodetic { latitude_deg, longitude_deg: 0.0, height_m: z.abs() - b };
    }
    let c = e2 * e2 * f * r * r / (g * g * g);
    let s = (1.0 + c + (c * c + 2.0 * c).sqrt()).cbrt();
    let p = f / (3.0 * (s + 1.0 / s + 1.0).powi(2) * g * g);
    let q = (1.0 + 2.0 * e2 * e2 * p).sqrt();
    let r0 = -(p * e2 * r) / (1.0 + q)
        + (0.5 * a * a * (1.0 + 1.0 / q) - p * (1.0 - e2) * z * z / (q * (1.0 + q)) - 0.5 * p * r * r).max(0.0).sqrt();
    let u = ((r - e2 * r0).powi(2) + z * z).sqrt();
    let v = ((r - e2 * r0).powi(2) + (1.0 - e2) * z * z).sqrt();
    let z0 = b * b * z / (a * v);
    Geodetic {
        latitude_deg: (z + ep2 * z0).atan2(r).to_degrees(),
        longitude_deg: y.atan2(x).to_degrees(),
        height_m: u * (1.0 - b * b / (a * v)),
    }
}

/// Converts between geodetic fixes and the mission's local ENU frame.
#[derive(Debug, Clone, Copy)]
pub struct LocalFrame {
    origin_ecef: Vector3<f64>,
    enu_from_ecef: Matrix3<f64>,
}

impl LocalFrame {
    /// A local ENU frame with its origin at `origin`.
    pub fn new(origin: &Geodetic) -> Self {
        let latitude = origin.latitude_deg.to_radians();
        let longitude = origin.longitude_deg.to_radians();
        let (sin_lat, cos_lat) = latitude.sin_cos();
        let (sin_lon, cos_lon) = longitude.sin_cos();
        let enu_from_ecef = Matrix3::new(
            -sin_lon,
            cos_lon,
            0.0,
            -sin_lat * cos_lon,
            -sin_lat * sin_lon,
            cos_lat,
            cos_lat * cos_lon,
            cos_lat * sin_lon,
            sin_lat,
        );
        let o = geodetic_to_ecef(origin);
        Self { origin_ecef: Vector3::new(o[0], o[1], o[2]), enu_from_ecef }
    }

    /// Geodetic fix → local ENU, m.
    pub fn geodetic_to_enu(&self, point: &Geodetic) -> [f64; 3] {
        let e = geodetic_to_ecef(point);
        let local = self.enu_from_ecef * (Vector3::new(e[0], e[1], e[2]) - self.origin_ecef);
        [local.x, local.y, local.z]
    }

    /// Local ENU, m → geodetic fix.
    pub fn enu_to_geodetic(&self, enu: [f64; 3]) -> Geodetic {
        let e = self.enu_from_ecef.transpose() * Vector3::new(enu[0], enu[1], enu[2]) + self.origin_ecef;
        ecef_to_geodetic([e.x, e.y, e.z])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    // References computed independently with pyproj 3.7.2 (PROJ): ECEF via EPSG:4979 → EPSG:4978,
    // ENU via the pipeline `+proj=cart +ellps=WGS84` then `+proj=topocentric +lat_0 +lon_0 +h_0`.
    const SALT_LAKE: Geodetic = Geodetic { latitude_deg: 40.7649, longitude_deg: -111.8421, height_m: 1400.0 };
    const SYDNEY: Geodetic = Geodetic { latitude_deg: -33.8688, longitude_deg: 151.2093, height_m: 20.0 };

    fn references() -> Vec<(Geodetic, Geodetic, [f64; 3], [f64; 3])> {
        let g = |latitude_deg, longitude_deg, height_m| Geodetic { latitude_deg, longitude_deg, height_m };
        vec![
            (SALT_LAKE, g(40.7658, -111.8409, 1410.0), [-1800137.3370, -4491363.5527, 4143680.3588], [101.3411, 99.9673, 9.9984]),
            (SALT_LAKE, g(40.77, -111.83, 1350.0), [-1799152.6885, -4491380.9640, 4143994.4945], [1021.7823, 566.5426, -50.1069]),
            (SALT_LAKE, g(40.85, -111.70, 2500.0), [-1787131.8148, -4490863.9389, 4151472.2589], [11987.3507, 9463.7869, 1081.7203]),
            (SYDNEY, g(-33.86, 151.22, 120.0), [-4647092.0645, 2552648.4857, -3533628.7384], [990.1546, 976.0624, 99.8483]),
            (SYDNEY, g(-33.9, 151.1, 0.0), [-4639483.0770, 2561132.2553, -3537245.3479], [-10109.4681, -3466.0870, -28.9487]),
        ]
    }

    #[test]
    fn ecef_and_enu_match_pyproj_to_1_mm() {
        for (origin, point, ecef, enu) in references() {
            let e = geodetic_to_ecef(&point);
            let l = LocalFrame::new(&origin).geodetic_to_enu(&point);
            for k in 0..3 {
                // References are printed to 0.1 mm; 1 mm tolerance.
                assert_abs_diff_eq!(e[k], ecef[k], epsilon = 1e-3);
                assert_abs_diff_eq!(l[k], enu[k], epsilon = 1e-3);
            }
        }
        let origin_ecef = geodetic_to_ecef(&SALT_LAKE);
        assert_abs_diff_eq!(origin_ecef[0], -1800252.8710, epsilon = 1e-3);
        assert_abs_diff_eq!(origin_ecef[2], 4143598.1155, epsilon = 1e-3);
    }

    #[test]
    fn zhu_inverse_round_trips() {
        for (origin, point, _, _) in references() {
            let frame = LocalFrame::new(&origin);
            let back = frame.enu_to_geodetic(frame.geodetic_to_enu(&point));
            // 1e-9 degrees ≈ 0.1 mm.
            assert_abs_diff_eq!(back.latitude_deg, point.latitude_deg, epsilon = 1e-9);
            assert_abs_diff_eq!(back.longitude_deg, point.longitude_deg, epsilon = 1e-9);
            assert_abs_diff_eq!(back.height_m, point.height_m, epsilon = 1e-4);
        }
        let pole = ecef_to_geodetic([0.0, 0.0, 6_356_752.314_245 + 10.0]);
        assert_abs_diff_eq!(pole.latitude_deg, 90.0, epsilon = 1e-12);
        assert_abs_diff_eq!(pole.height_m, 10.0, epsilon = 1e-5);
    }

    #[test]
    fn ned_enu_and_attitude_conventions() {
        assert_eq!(ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0]);
        assert_eq!(enu_to_ned(ned_to_enu([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0]);
        // Level, nose north (NED yaw 0) = ENU yaw +90°: body x points along ENU +y.
        let q = ned_euler_to_enu_quaternion(0.0, 0.0, 0.0);
        let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
        let nose = r * Vector3::x();
        assert_abs_diff_eq!(nose.y, 1.0, epsilon = 1e-12);
        let up = r * Vector3::z();
        assert_abs_diff_eq!(up.z, 1.0, epsilon = 1e-12);
        // Positive NED pitch raises the nose: ENU nose gets +z.
        let q = ned_euler_to_enu_quaternion(0.0, 0.3, 0.0);
        let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
        assert_abs_diff_eq!((r * Vector3::x()).z, 0.3f64.sin(), epsilon = 1e-12);
        // Round trip ENU → NED.
        let back = enu_quaternion_to_ned(ned_euler_to_enu_quaternion(0.1, -0.2, 2.0));
        let expected = UnitQuaternion::from_euler_angles(0.1, -0.2, 2.0);
        let dot = back[0] * expected.w + back[1] * expected.i + back[2] * expected.j + back[3] * expected.k;
        assert_abs_diff_eq!(dot.abs(), 1.0, epsilon = 1e-12);
    }
}
