//! WGS-84 geodesy: geodetic ↔ ECEF ↔ local ENU about a geodetic origin.
//!
//! The emulated autopilot reports GLOBAL_POSITION_INT from the simulated ENU position; the
//! controller turns it back into ENU (GPS → ECEF → ENU), so both sides must agree on WGS-84.

use serde::{Deserialize, Serialize};

/// WGS-84 semi-major axis (m).
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS-84 first eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A geodetic position on WGS-84.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geodetic {
    /// Latitude (degrees, north positive).
    pub latitude_deg: f64,
    /// Longitude (degrees, east positive).
    pub longitude_deg: f64,
    /// Height above the WGS-84 ellipsoid (m).
    pub height_m: f64,
}

impl Default for Geodetic {
    /// The University of Utah campus (the paper's group), 1 430 m: an arbitrary but real place.
    fn default() -> Self {
        Self { latitude_deg: 40.7649, longitude_deg: -111.8421, height_m: 1430.0 }
    }
}

/// Geodetic → ECEF (m).
pub fn geodetic_to_ecef(g: &Geodetic) -> [f64; 3] {
    let lat = g.latitude_deg.to_radians();
    let lon = g.longitude_deg.to_radians();
    let (sl, cl) = lat.sin_cos();
    let (so, co) = lon.sin_cos();
    let n = WGS84_A_M / (1.0 - WGS84_E2 * sl * sl).sqrt();
    [(n + g.height_m) * cl * co, (n + g.height_m) * cl * so, (n * (1.0 - WGS84_E2) + g.height_m) * sl]
}

/// ECEF (m) → geodetic, by fixed-point iteration on the latitude (converges to < 1e-12 rad in a
/// handful of iterations anywhere near the Earth's surface).
pub fn ecef_to_geodetic(p: [f64; 3]) -> Geodetic {
    let [x, y, z] = p;
    let lon = y.atan2(x);
    let rho = (x * x + y * y).sqrt();
    let mut lat = z.atan2(rho * (1.0 - WGS84_E2));
    let mut h = 0.0;
    for _ in 0..10 {
        let s = lat.sin();
        let n = WGS84_A_M / (1.0 - WGS84_E2 * s * s).sqrt();
        h = if lat.cos().abs() > 1e-9 { rho / lat.cos() - n } else { z.abs() - n * (1.0 - WGS84_E2) };
        let next = z.atan2(rho * (1.0 - WGS84_E2 * n / (n + h)));
        if (next - lat).abs() < 1e-14 {
            lat = next;
            break;
        }
        lat = next;
    }
    Geodetic { latitude_deg: lat.to_degrees(), longitude_deg: lon.to_degrees(), height_m: h }
}

/// Rows of the ECEF → ENU rotation at `origin` (east, north, up unit vectors in ECEF).
fn enu_axes(origin: &Geodetic) -> [[f64; 3]; 3] {
    let lat = origin.latitude_deg.to_radians();
    let lon = origin.longitude_deg.to_radians();
    let (sl, cl) = lat.sin_cos();
    let (so, co) = lon.sin_cos();
    [[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]]
}

/// Local ENU (m) about `origin` → geodetic.
pub fn enu_to_geodetic(enu_m: [f64; 3], origin: &Geodetic) -> Geodetic {
    let o = geodetic_to_ecef(origin);
    let r = enu_axes(origin);
    let mut p = o;
    for (i, pi) in p.iter_mut().enumerate() {
        *pi += r[0][i] * enu_m[0] + r[1][i] * enu_m[1] + r[2][i] * enu_m[2];
    }
    ecef_to_geodetic(p)
}

/// Geodetic → local ENU (m) about `origin`.
pub fn geodetic_to_enu(g: &Geodetic, origin: &Geodetic) -> [f64; 3] {
    let o = geodetic_to_ecef(origin);
    let p = geodetic_to_ecef(g);
    let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
    let r = enu_axes(origin);
    [
        r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
        r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
        r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    #[test]
    fn equator_prime_meridian_is_semi_major_axis() {
        let p = geodetic_to_ecef(&Geodetic { latitude_deg: 0.0, longitude_deg: 0.0, height_m: 0.0 });
        assert_relative_eq!(p[0], WGS84_A_M);
        assert!(p[1].abs() < 1e-9 && p[2].abs() < 1e-9);
        // The pole sits at the semi-minor axis b = a (1 − f).
        let n = geodetic_to_ecef(&Geodetic { latitude_deg: 90.0, longitude_deg: 0.0, height_m: 0.0 });
        assert_relative_eq!(n[2], WGS84_A_M * (1.0 - WGS84_F), max_relative = 1e-12);
    }

    #[test]
    fn one_degree_of_latitude_is_about_111_km() {
        // Meridian arc for 1° near 40.76° N is ≈ 111.03 km (standard tables).
        let o = Geodetic::default();
        let g = Geodetic { latitude_deg: o.latitude_deg + 1.0, ..o };
        let enu = geodetic_to_enu(&g, &o);
        assert!((enu[1] - 111_030.0).abs() < 100.0, "{enu:?}");
    }

    proptest! {
        #[test]
        fn enu_roundtrip(e in -500.0f64..500.0, n in -500.0f64..500.0, u in -50.0f64..100.0,
                         lat in -80.0f64..80.0, lon in -179.0f64..179.0) {
            let origin = Geodetic { latitude_deg: lat, longitude_deg: lon, height_m: 100.0 };
            let g = enu_to_geodetic([e, n, u], &origin);
            let back = geodetic_to_enu(&g, &origin);
            prop_assert!((back[0] - e).abs() < 1e-6 && (back[1] - n).abs() < 1e-6 && (back[2] - u).abs() < 1e-6);
        }
    }
}
