//! Optimal reciprocal collision avoidance in 3-D (van den Berg et al. 2011, the RVO2-3D method).
//!
//! Every neighbour contributes one half-space of permitted velocities (the ORCA plane, built from
//! the velocity obstacle: a cone truncated by a sphere at the time horizon τ). The velocity closest to
//! the preferred one inside all half-spaces and the max-speed sphere is found by an incremental
//! randomized-order-free LP cascade (`linear_program1/2/3`); when the half-spaces have an empty
//! intersection (dense crowds) `linear_program4` instead minimizes the largest violation.
//!
//! Degenerate cases the reference code divides by zero on are guarded here:
//! - a relative velocity exactly on the cone axis (collinear head-on approach) or exactly at the
//!   centre of the cut-off sphere: the closest boundary direction is not unique; a deterministic
//!   direction that is odd in the relative position is chosen, so both agents of a pair pick
//!   opposite directions and the avoidance stays reciprocal;
//! - agents already overlapping (including exactly coincident positions);
//! - non-finite inputs (a neighbour with a NaN field is skipped; a non-finite own state gives zero).
//!
//! # Vertical speed
//!
//! When the half-spaces have no common point, `linear_program4` optimizes along a direction
//! that is horizontal for a team at one altitude (every ORCA normal is), and the LP on the
//! vertical intersection line of two such planes then lands on the speed sphere: full-speed
//! climbs and dives out of a planar encounter. A [`VerticalLimit`]
//! ([`OrcaSolver::with_vertical_limit`]) adds, whenever a neighbour's half-space excludes the
//! preferred velocity, the slab `|v_z − c| ≤ max_vertical_deviation_m_s` around `c`, the
//! preferred `v_z` clamped to `±max_vertical_speed_m_s`, widened to include `v_z = 0` (a climb
//! or descent may always be stopped) and kept within `±max_vertical_speed_m_s`, as two hard
//! constraints that every LP level keeps, the infeasible
//! case included: the avoidance is then resolved horizontally, as in the paper's planar
//! setting. When ORCA need not act the velocity is the preferred one, unbounded. Where the
//! optimization direction is perpendicular to such a line (every point of it equally good),
//! `linear_program1` takes the point nearest zero velocity instead of an end on the sphere.

use nalgebra::Vector3;

/// Numerical tolerance of the LP (squared lengths / denominators), as in RVO2-3D.
const RVO_EPSILON: f64 = 1e-5;
/// Half-angle of the cone around the head-on axis inside which the cut-off-sphere case breaks the
/// symmetry (rad). 0.1 rad (5.7°): large enough that an exact head-on pair sidesteps at once,
/// small enough that ordinary encounters use the exact nearest-boundary plane of the reference.
const TIE_BREAK_ANGLE_RAD: f64 = 0.1;
/// Below this length (m/s) a vector is treated as zero when a direction is needed.
const DIRECTION_EPSILON: f64 = 1e-12;
/// |cos| between a unit optimization direction and a line below which they count as
/// perpendicular in `linear_program1` (round-off of exactly perpendicular unit vectors).
const DIRECTION_TIE_EPSILON: f64 = 1e-9;

/// One agent as seen by ORCA: a sphere moving at constant velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agent {
    /// Position, local ENU, m.
    pub position: [f64; 3],
    /// Velocity, local ENU, m/s.
    pub velocity: [f64; 3],
    /// Radius of the sphere the agent occupies, m.
    pub radius_m: f64,
    /// Largest speed the agent may be commanded, m/s.
    pub max_speed_m_s: f64,
}

impl Agent {
    fn is_finite(&self) -> bool {
        self.position.iter().chain(self.velocity.iter()).all(|v| v.is_finite())
            && self.radius_m.is_finite()
            && self.max_speed_m_s.is_finite()
    }
}

/// Bounds on the vertical component of the ORCA velocity (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerticalLimit {
    /// Largest |v_z| ORCA commands while avoiding, m/s.
    pub max_vertical_speed_m_s: f64,
    /// Largest change ORCA makes to the preferred v_z, m/s.
    pub max_vertical_deviation_m_s: f64,
}

impl VerticalLimit {
    /// The slab's hard planes for preferred vertical velocity `preferred_vz` inside the speed
    /// sphere of radius `radius`: a bound the sphere already enforces is left out. Nothing for
    /// a limit that is not finite and positive.
    fn planes(&self, preferred_vz: f64, radius: f64, out: &mut Vec<Plane>) {
        let (speed, deviation) = (self.max_vertical_speed_m_s, self.max_vertical_deviation_m_s);
        if !(speed.is_finite() && speed > 0.0 && deviation.is_finite() && deviation > 0.0) {
            return;
        }
        let centre = preferred_vz.clamp(-speed, speed);
        // stopping the climb or descent is always allowed (a teammate above or below)
        let upper = (centre + deviation).max(0.0).min(speed);
        let lower = (centre - deviation).min(0.0).max(-speed);
        if upper < radius {
            out.push(Plane { point: Vector3::new(0.0, 0.0, upper), normal: -Vector3::z() });
        }
        if lower > -radius {
            out.push(Plane { point: Vector3::new(0.0, 0.0, lower), normal: Vector3::z() });
        }
    }
}

/// A half-space of permitted velocities: `{ v : (v − point) · normal ≥ 0 }`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfSpace {
    /// A point on the bounding plane, m/s.
    pub point: [f64; 3],
    /// Unit normal pointing into the permitted side.
    pub normal: [f64; 3],
}

#[derive(Debug, Clone, Copy)]
struct Plane {
    point: Vector3<f64>,
    normal: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Line {
    point: Vector3<f64>,
    direction: Vector3<f64>,
}

fn vec3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

fn arr(v: Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// A unit vector perpendicular to `axis` that is an odd function of `axis`
/// (`perpendicular(−a) = −perpendicular(a)`), so the two agents of a pair choose opposite
/// sidestep directions. The reference axis is the coordinate axis along which `axis` is smallest
/// in magnitude (ties broken x before y before z), which depends only on |axis| components.
fn odd_perpendicular(axis: &Vector3<f64>) -> Vector3<f64> {
    let abs = axis.abs();
    let reference = if abs.x <= abs.y && abs.x <= abs.z {
        Vector3::x()
    } else if abs.y <= abs.z {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let cross = axis.cross(&reference);
    let norm = cross.norm();
    if norm > DIRECTION_EPSILON {
        cross / norm
    } else {
        // axis is zero: no geometric preference left; any fixed direction will do.
        Vector3::x()
    }
}

/// The ORCA half-space that `own` must respect with respect to `other`.
///
/// `time_horizon_s` is τ (how long velocities must stay collision free), `dt_s` the control period
/// used when the agents already overlap (resolve the overlap within one step).
pub fn orca_half_space(own: &Agent, other: &Agent, time_horizon_s: f64, dt_s: f64) -> HalfSpace {
    let plane = half_space_internal(own, other, time_horizon_s, dt_s);
    HalfSpace { point: arr(plane.point), normal: arr(plane.normal) }
}

fn half_space_internal(own: &Agent, other: &Agent, time_horizon_s: f64, dt_s: f64) -> Plane {
    let own_velocity = vec3(own.velocity);
    let relative_position = vec3(other.position) - vec3(own.position);
    let relative_velocity = own_velocity - vec3(other.velocity);
    let distance_sq = relative_position.norm_squared();
    let combined_radius = own.radius_m + other.radius_m;
    let combined_radius_sq = combined_radius * combined_radius;

    let (normal, u) = if distance_sq > combined_radius_sq {
        // No collision yet.
        let inverse_horizon = 1.0 / time_horizon_s;
        let w = relative_velocity - inverse_horizon * relative_position;
        let w_length_sq = w.norm_squared();
        let dot = w.dot(&relative_position);
        if dot < 0.0 && dot * dot > combined_radius_sq * w_length_sq {
            // Closest boundary point is on the cut-off sphere (radius R/τ, centre p/τ).
            let w_length = w_length_sq.sqrt();
            let back = -relative_position / distance_sq.sqrt();
            let unit_w = if w_length > DIRECTION_EPSILON { w / w_length } else { back };
            let cos_from_axis = unit_w.dot(&back);
            if cos_from_axis > TIE_BREAK_ANGLE_RAD.cos() {
                // Within the tie-break cone of the axis (exact or nearly head-on): the nearest cap
                // point is straight back, so both agents only brake and never pass (the symmetric
                // deadlock of the reference). Use instead the cap point at the tie-break angle on
                // the side w leans to (an odd perpendicular when exactly on the axis). Its tangent
                // plane still excludes the velocity obstacle (convex), so safety is kept.
                let lateral = unit_w - cos_from_axis * back;
                let lateral_norm = lateral.norm();
                let side = if lateral_norm > 1e-9 { lateral / lateral_norm } else { odd_perpendicular(&relative_position) };
                let normal = TIE_BREAK_ANGLE_RAD.cos() * back + TIE_BREAK_ANGLE_RAD.sin() * side;
                let boundary = inverse_horizon * relative_position + combined_radius * inverse_horizon * normal;
                (normal, boundary - relative_velocity)
            } else {
                (unit_w, (combined_radius * inverse_horizon - w_length) * unit_w)
            }
        } else {
            // Closest boundary point is on the cone's side: v − t·p with
            // |v − t·p|² = |p × v|² / (|p|² − R²), larger root.
            let a = distance_sq;
            let b = relative_position.dot(&relative_velocity);
            let cross_sq = relative_position.cross(&relative_velocity).norm_squared();
            let c = relative_velocity.norm_squared() - cross_sq / (distance_sq - combined_radius_sq);
            let discriminant = (b * b - a * c).max(0.0);
            let t = (b + discriminant.sqrt()) / a;
            let w = relative_velocity - t * relative_position;
            let w_length = w.norm();
            // Exactly on the axis (collinear approach) the reference divides 0/0. The distance from
            // the axis to the cone side is t·R in every perpendicular direction; pick an odd one.
            let scale = relative_velocity.norm().max(1.0);
            let unit_w = if w_length > DIRECTION_EPSILON * scale {
                w / w_length
            } else {
                // Limit of w/|w| as the offset from the axis → 0: the cone side's outward normal,
                // cos α · e⊥ − sin α · p̂ with sin α = R/|p|.
                let distance = distance_sq.sqrt();
                let sin_half_angle = (combined_radius / distance).clamp(0.0, 1.0);
                let cos_half_angle = (1.0 - sin_half_angle * sin_half_angle).sqrt();
                cos_half_angle * odd_perpendicular(&relative_position) - sin_half_angle * (relative_position / distance)
            };
            (unit_w, (combined_radius * t - w_length) * unit_w)
        }
    } else {
        // Already overlapping: leave the overlap within one control period.
        let inverse_step = 1.0 / dt_s;
        let w = relative_velocity - inverse_step * relative_position;
        let w_length = w.norm();
        let unit_w = if w_length > DIRECTION_EPSILON {
            w / w_length
        } else {
            let distance = distance_sq.sqrt();
            if distance > DIRECTION_EPSILON {
                -relative_position / distance
            } else {
                Vector3::x()
            }
        };
        (unit_w, (combined_radius * inverse_step - w_length) * unit_w)
    };
    // Each agent takes half the responsibility (reciprocity).
    Plane { point: own_velocity + 0.5 * u, normal }
}

/// All ORCA half-spaces of `own` with respect to `neighbours` (non-finite neighbours skipped).
pub fn orca_half_spaces(own: &Agent, neighbours: &[Agent], time_horizon_s: f64, dt_s: f64) -> Vec<HalfSpace> {
    let mut planes = Vec::with_capacity(neighbours.len());
    collect_planes(own, neighbours, time_horizon_s, dt_s, &mut planes);
    planes.iter().map(|p| HalfSpace { point: arr(p.point), normal: arr(p.normal) }).collect()
}

fn collect_planes(own: &Agent, neighbours: &[Agent], time_horizon_s: f64, dt_s: f64, planes: &mut Vec<Plane>) {
    for other in neighbours.iter().filter(|n| n.is_finite()) {
        let plane = half_space_internal(own, other, time_horizon_s, dt_s);
        if plane.point.iter().chain(plane.normal.iter()).all(|v| v.is_finite()) {
            planes.push(plane);
        }
    }
}

/// The ORCA velocity (eq 29): the velocity closest to `preferred_velocity` that respects every
/// neighbour's half-space and `own.max_speed_m_s`; if none exists, the velocity that minimizes the
/// largest half-space violation.
///
/// Total on any input: non-finite own state or non-positive parameters give zero velocity.
pub fn orca_velocity(own: &Agent, neighbours: &[Agent], preferred_velocity: [f64; 3], time_horizon_s: f64, dt_s: f64) -> [f64; 3] {
    let mut planes = Vec::with_capacity(neighbours.len());
    orca_velocity_with_buffer(own, neighbours, preferred_velocity, time_horizon_s, dt_s, None, &mut planes)
}

/// Like [`orca_velocity`], within `vertical` when given, reusing `planes` (no allocation in a
/// steady loop).
fn orca_velocity_with_buffer(
    own: &Agent,
    neighbours: &[Agent],
    preferred_velocity: [f64; 3],
    time_horizon_s: f64,
    dt_s: f64,
    vertical: Option<&VerticalLimit>,
    planes: &mut Vec<Plane>,
) -> [f64; 3] {
    let parameters_ok = own.is_finite()
        && preferred_velocity.iter().all(|v| v.is_finite())
        && time_horizon_s.is_finite()
        && time_horizon_s > 0.0
        && dt_s.is_finite()
        && dt_s > 0.0
        && own.max_speed_m_s > 0.0;
    if !parameters_ok {
        return [0.0; 3];
    }
    planes.clear();
    let radius = own.max_speed_m_s;
    // the vertical slab first: hard constraints of every LP level, only when avoiding
    let mut hard = 0;
    if let Some(limit) = vertical {
        if neighbours.iter().any(Agent::is_finite) {
            limit.planes(preferred_velocity[2], radius, planes);
            hard = planes.len();
        }
    }
    collect_planes(own, neighbours, time_horizon_s, dt_s, planes);
    if hard > 0 {
        // ORCA changes nothing when the preferred velocity (within the speed sphere) is
        // permitted: the slab then stays out, and the preferred velocity is kept as it is
        let preferred = vec3(preferred_velocity);
        let start = if preferred.norm_squared() > radius * radius { preferred.normalize() * radius } else { preferred };
        let avoiding = planes.iter().skip(hard).any(|p| p.normal.dot(&(p.point - start)) > 0.0);
        if !avoiding {
            planes.drain(..hard);
            hard = 0;
        }
    }
    let mut result = Vector3::zeros();
    let fail = linear_program3(planes, radius, &vec3(preferred_velocity), false, &mut result);
    if fail < planes.len() {
        linear_program4(planes, fail.max(hard), hard, radius, &mut result);
    }
    if result.iter().all(|v| v.is_finite()) {
        arr(result)
    } else {
        [0.0; 3]
    }
}

/// Reusable ORCA solver that keeps its half-space buffer between calls.
#[derive(Debug, Default, Clone)]
pub struct OrcaSolver {
    planes: Vec<Plane>,
    vertical: Option<VerticalLimit>,
}

impl OrcaSolver {
    /// A solver with room for `capacity` neighbours before it allocates.
    pub fn with_capacity(capacity: usize) -> Self {
        Self { planes: Vec::with_capacity(capacity + 2), vertical: None }
    }

    /// The same solver keeping the vertical velocity within `limit` while it avoids (see the
    /// module docs).
    pub fn with_vertical_limit(mut self, limit: VerticalLimit) -> Self {
        self.vertical = Some(limit);
        self
    }

    /// Same as [`orca_velocity`] (within the vertical limit, if set), without allocating once
    /// warmed up.
    pub fn velocity(
        &mut self,
        own: &Agent,
        neighbours: &[Agent],
        preferred_velocity: [f64; 3],
        time_horizon_s: f64,
        dt_s: f64,
    ) -> [f64; 3] {
        orca_velocity_with_buffer(own, neighbours, preferred_velocity, time_horizon_s, dt_s, self.vertical.as_ref(), &mut self.planes)
    }
}

/// The LP on a line inside the speed sphere, constrained by planes `0..plane_count`.
fn linear_program1(
    planes: &[Plane],
    plane_count: usize,
    line: &Line,
    radius: f64,
    optimum: &Vector3<f64>,
    direction_optimum: bool,
    result: &mut Vector3<f64>,
) -> bool {
    let dot = line.point.dot(&line.direction);
    let discriminant = dot * dot + radius * radius - line.point.norm_squared();
    if discriminant < 0.0 {
        // The line misses the speed sphere.
        return false;
    }
    let sqrt_discriminant = discriminant.sqrt();
    let mut t_left = -dot - sqrt_discriminant;
    let mut t_right = -dot + sqrt_discriminant;
    for plane in planes.iter().take(plane_count) {
        let numerator = (plane.point - line.point).dot(&plane.normal);
        let denominator = line.direction.dot(&plane.normal);
        if denominator * denominator <= RVO_EPSILON {
            // Line (almost) parallel to this plane.
            if numerator > 0.0 {
                return false;
            }
            continue;
        }
        let t = numerator / denominator;
        if denominator >= 0.0 {
            t_left = t_left.max(t);
        } else {
            t_right = t_right.min(t);
        }
        if t_left > t_right {
            return false;
        }
    }
    let t = if direction_optimum {
        let along = optimum.dot(&line.direction);
        if along.abs() <= DIRECTION_TIE_EPSILON {
            // The direction is perpendicular to the line (a horizontal direction on the vertical
            // intersection of two planes with horizontal normals): every point of the segment is
            // as good. Take the one nearest zero velocity rather than an end on the sphere.
            (-line.point.dot(&line.direction)).clamp(t_left, t_right)
        } else if along > 0.0 {
            t_right
        } else {
            t_left
        }
    } else {
        line.direction.dot(&(optimum - line.point)).clamp(t_left, t_right)
    };
    *result = line.point + t * line.direction;
    true
}

/// The LP on plane `plane_index` inside the speed sphere, constrained by planes `0..plane_index`.
fn linear_program2(
    planes: &[Plane],
    plane_index: usize,
    radius: f64,
    optimum: &Vector3<f64>,
    direction_optimum: bool,
    result: &mut Vector3<f64>,
) -> bool {
    let Some(this) = planes.get(plane_index).copied() else { return false };
    let plane_distance = this.point.dot(&this.normal);
    let plane_distance_sq = plane_distance * plane_distance;
    let radius_sq = radius * radius;
    if plane_distance_sq > radius_sq {
        // The plane misses the speed sphere.
        return false;
    }
    let plane_radius_sq = radius_sq - plane_distance_sq;
    let plane_centre = plane_distance * this.normal;
    if direction_optimum {
        let in_plane = optimum - optimum.dot(&this.normal) * this.normal;
        let in_plane_sq = in_plane.norm_squared();
        *result = if in_plane_sq <= RVO_EPSILON { plane_centre } else { plane_centre + (plane_radius_sq / in_plane_sq).sqrt() * in_plane };
    } else {
        *result = optimum + (this.point - optimum).dot(&this.normal) * this.normal;
        if result.norm_squared() > radius_sq {
            let offset = *result - plane_centre;
            let offset_sq = offset.norm_squared();
            *result = if offset_sq > 0.0 { plane_centre + (plane_radius_sq / offset_sq).sqrt() * offset } else { plane_centre };
        }
    }
    for i in 0..plane_index {
        let Some(earlier) = planes.get(i).copied() else { return false };
        if earlier.normal.dot(&(earlier.point - *result)) > 0.0 {
            // The result violates plane i: optimize on the intersection line of the two planes.
            let cross = earlier.normal.cross(&this.normal);
            if cross.norm_squared() <= RVO_EPSILON {
                // (Almost) parallel: plane i invalidates this plane entirely.
                return false;
            }
            let direction = cross.normalize();
            let line_normal = direction.cross(&this.normal);
            let point = this.point + ((earlier.point - this.point).dot(&earlier.normal) / line_normal.dot(&earlier.normal)) * line_normal;
            let line = Line { point, direction };
            if !linear_program1(planes, i, &line, radius, optimum, direction_optimum, result) {
                return false;
            }
        }
    }
    true
}

/// The full 3-D LP. Returns the number of planes satisfied before the first failure
/// (`planes.len()` on success); `result` holds the best velocity for the satisfied prefix.
fn linear_program3(planes: &[Plane], radius: f64, optimum: &Vector3<f64>, direction_optimum: bool, result: &mut Vector3<f64>) -> usize {
    *result = if direction_optimum {
        // `optimum` is a unit direction here.
        optimum * radius
    } else if optimum.norm_squared() > radius * radius {
        optimum.normalize() * radius
    } else {
        *optimum
    };
    for (i, plane) in planes.iter().enumerate() {
        if plane.normal.dot(&(plane.point - *result)) > 0.0 {
            let previous = *result;
            if !linear_program2(planes, i, radius, optimum, direction_optimum, result) {
                *result = previous;
                return i;
            }
        }
    }
    planes.len()
}

/// Infeasible case: minimize the largest violation over planes `begin..` (those before `begin`
/// are kept satisfied, the LP already found a point for them). The first `hard` planes (the
/// vertical slab) are constraints of every re-optimization, never traded against a violation.
fn linear_program4(planes: &[Plane], begin: usize, hard: usize, radius: f64, result: &mut Vector3<f64>) {
    let mut distance = 0.0;
    let mut projected: Vec<Plane> = Vec::with_capacity(planes.len());
    for i in begin..planes.len() {
        let Some(this) = planes.get(i).copied() else { return };
        if this.normal.dot(&(this.point - *result)) > distance {
            // The result violates plane i by more than the current worst: re-optimize in the space
            // of planes equidistant from plane i and each earlier plane, within the hard ones.
            projected.clear();
            projected.extend(planes.iter().take(hard.min(i)).copied());
            for earlier in planes.iter().take(i).skip(hard) {
                let cross = earlier.normal.cross(&this.normal);
                let point = if cross.norm_squared() <= RVO_EPSILON {
                    if this.normal.dot(&earlier.normal) > 0.0 {
                        // Same direction: the earlier plane adds nothing.
                        continue;
                    }
                    // Opposite directions: the bisector lies midway.
                    0.5 * (this.point + earlier.point)
                } else {
                    let line_normal = cross.cross(&this.normal);
                    this.point + ((earlier.point - this.point).dot(&earlier.normal) / line_normal.dot(&earlier.normal)) * line_normal
                };
                let normal_difference = earlier.normal - this.normal;
                let length = normal_difference.norm();
                if length <= DIRECTION_EPSILON {
                    continue;
                }
                projected.push(Plane { point, normal: normal_difference / length });
            }
            let previous = *result;
            if linear_program3(&projected, radius, &this.normal, true, result) < projected.len() {
                // Cannot happen in exact arithmetic; keep the previous result on round-off.
                *result = previous;
            }
            distance = this.normal.dot(&(this.point - *result));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;
    use proptest::prelude::*;

    fn agent(position: [f64; 3], velocity: [f64; 3], radius_m: f64) -> Agent {
        Agent { position, velocity, radius_m, max_speed_m_s: 3.5 }
    }

    fn assert_vec(actual: [f64; 3], expected: [f64; 3], tolerance: f64) {
        for k in 0..3 {
            assert_abs_diff_eq!(actual[k], expected[k], epsilon = tolerance);
        }
    }

    #[test]
    fn cut_off_sphere_half_space_by_hand() {
        // Other 10 m east, still; own velocity (0, 2, 0); combined radius 2, τ = 2. The truncation
        // sphere has centre p/τ = (5,0,0) and radius R/τ = 1; v = (0,2,0) lies 0.38 rad off the axis
        // (outside the tie-break cone), so the nearest boundary point is on the ray from the centre
        // through v: w = v − p/τ = (−5, 2, 0), u = (1 − |w|)·ŵ, half of it is own responsibility.
        let own = agent([0.0; 3], [0.0, 2.0, 0.0], 1.0);
        let other = agent([10.0, 0.0, 0.0], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &other, 2.0, 0.1);
        let w_length = 29f64.sqrt();
        let unit_w = [-5.0 / w_length, 2.0 / w_length, 0.0];
        let u = unit_w.map(|c| (1.0 - w_length) * c);
        assert_vec(h.normal, unit_w, 1e-12);
        assert_vec(h.point, [0.5 * u[0], 2.0 + 0.5 * u[1], 0.0], 1e-12);
    }

    #[test]
    fn tie_break_on_axis_by_hand() {
        // Both still on the x axis, 10 m apart (exactly head-on, the reference's symmetric deadlock).
        // The plane touches the cap at 0.1 rad from the back pole, towards the odd perpendicular
        // of p = (10,0,0), which is +z (reference axis y: p × y = +z):
        // n = (−cos 0.1, 0, sin 0.1), boundary b = (5,0,0) + 1·n, u = b − 0, point = u/2.
        let own = agent([0.0; 3], [0.0; 3], 1.0);
        let other = agent([10.0, 0.0, 0.0], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &other, 2.0, 0.1);
        let n = [-(0.1f64.cos()), 0.0, 0.1f64.sin()];
        assert_vec(h.normal, n, 1e-12);
        assert_vec(h.point, [0.5 * (5.0 + n[0]), 0.0, 0.5 * n[2]], 1e-12);
        // The mirrored agent gets the mirrored plane (reciprocal sidestep).
        let mirrored = orca_half_space(&other, &own, 2.0, 0.1);
        assert_vec(mirrored.normal, n.map(|c| -c), 1e-12);
    }

    #[test]
    fn cone_side_half_space_by_hand() {
        // v_rel = (10,1,0) toward an obstacle at (10,0,0), combined radius 2: the closest point of the
        // VO boundary is the orthogonal projection onto the cone leg through the apex with direction
        // (cos α, sin α, 0), sin α = R/d = 0.2 (2-D geometry in the plane of p and v).
        let own = agent([0.0; 3], [10.0, 1.0, 0.0], 1.0);
        let other = agent([10.0, 0.0, 0.0], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &other, 2.0, 0.1);
        let sin_a: f64 = 0.2;
        let cos_a = (1.0 - sin_a * sin_a).sqrt();
        let along = 10.0 * cos_a + 1.0 * sin_a;
        let foot = [along * cos_a, along * sin_a, 0.0];
        let u = [foot[0] - 10.0, foot[1] - 1.0, 0.0];
        let u_len = (u[0] * u[0] + u[1] * u[1]).sqrt();
        assert_vec(h.normal, [u[0] / u_len, u[1] / u_len, 0.0], 1e-9);
        assert_vec(h.point, [10.0 + 0.5 * u[0], 1.0 + 0.5 * u[1], 0.0], 1e-9);
    }

    #[test]
    fn collinear_head_on_is_finite_and_reciprocal() {
        // v_rel exactly on the cone axis: the reference gives 0/0. Distance to the cone side is
        // |v| sin α = 10 · 0.2 = 2; the normal is the side's normal (−sin α along p, cos α across).
        let own = agent([0.0; 3], [5.0, 0.0, 0.0], 1.0);
        let other = agent([10.0, 0.0, 0.0], [-5.0, 0.0, 0.0], 1.0);
        let a = orca_half_space(&own, &other, 2.0, 0.1);
        let b = orca_half_space(&other, &own, 2.0, 0.1);
        let cos_a = (1.0f64 - 0.04).sqrt();
        assert_abs_diff_eq!(a.normal[0], -0.2, epsilon = 1e-12);
        let across = (a.normal[1].powi(2) + a.normal[2].powi(2)).sqrt();
        assert_abs_diff_eq!(across, cos_a, epsilon = 1e-12);
        // u = 2·n, half of it applied.
        for k in 0..3 {
            assert_abs_diff_eq!(a.point[k] - own.velocity[k], a.normal[k], epsilon = 1e-12);
        }
        // Reciprocity: the other agent's normal is the mirror image (opposite sidestep).
        assert_vec(b.normal, [-a.normal[0], -a.normal[1], -a.normal[2]], 1e-12);
    }

    #[test]
    fn overlap_half_space_by_hand() {
        // 1 m apart with combined radius 2, dt = 0.1: the pair must separate by 1 m within 0.1 s,
        // i.e. 10 m/s relative, 5 m/s each: permitted v_x ≤ −5.
        let own = agent([0.0; 3], [0.0; 3], 1.0);
        let other = agent([1.0, 0.0, 0.0], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &other, 2.0, 0.1);
        assert_vec(h.point, [-5.0, 0.0, 0.0], 1e-12);
        assert_vec(h.normal, [-1.0, 0.0, 0.0], 1e-12);
        // Exactly coincident and still: still a finite half-space.
        let same = agent([0.0; 3], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &same, 2.0, 0.1);
        assert!(h.point.iter().chain(h.normal.iter()).all(|v| v.is_finite()));
        let v = orca_velocity(&own, &[same], [1.0, 0.0, 0.0], 2.0, 0.1);
        assert!(v.iter().all(|c| c.is_finite()));
    }

    #[test]
    fn unconstrained_returns_preferred_clamped_to_max_speed() {
        let own = agent([0.0; 3], [0.0; 3], 1.0);
        assert_vec(orca_velocity(&own, &[], [1.0, 2.0, 0.5], 2.0, 0.1), [1.0, 2.0, 0.5], 0.0);
        let v = orca_velocity(&own, &[], [10.0, 0.0, 0.0], 2.0, 0.1);
        assert_vec(v, [3.5, 0.0, 0.0], 1e-12);
    }

    #[test]
    fn single_plane_projection_by_hand() {
        // One violated half-space and a preferred velocity inside the speed sphere: the answer is
        // the orthogonal projection of the preferred velocity onto the plane.
        let own = agent([0.0; 3], [0.0, 2.0, 0.0], 1.0);
        let other = agent([10.0, 0.0, 0.0], [0.0; 3], 1.0);
        let h = orca_half_space(&own, &other, 2.0, 0.1);
        let preferred = [3.0, 1.0, 0.0];
        let violation = (vec3(h.point) - vec3(preferred)).dot(&vec3(h.normal));
        assert!(violation > 0.0);
        let expected = vec3(preferred) + violation * vec3(h.normal);
        let v = orca_velocity(&own, &[other], preferred, 2.0, 0.1);
        assert_vec(v, arr(expected), 1e-12);
    }

    #[test]
    fn non_finite_inputs_are_total() {
        let own = agent([0.0; 3], [0.0; 3], 1.0);
        let bad = agent([f64::NAN, 0.0, 0.0], [0.0; 3], 1.0);
        assert_vec(orca_velocity(&own, &[bad], [1.0, 0.0, 0.0], 2.0, 0.1), [1.0, 0.0, 0.0], 0.0);
        let bad_own = agent([0.0; 3], [f64::INFINITY, 0.0, 0.0], 1.0);
        assert_eq!(orca_velocity(&bad_own, &[own], [1.0, 0.0, 0.0], 2.0, 0.1), [0.0; 3]);
        assert_eq!(orca_velocity(&own, &[], [1.0, 0.0, 0.0], 0.0, 0.1), [0.0; 3]);
    }

    /// Steps `agents` towards `goals` with ORCA; returns the smallest centre distance seen and
    /// the largest final distance to goal.
    fn swap_simulation(
        positions: &mut [[f64; 3]],
        goals: &[[f64; 3]],
        radius: f64,
        steps: usize,
        dt: f64,
    ) -> (f64, f64, Vec<Vec<[f64; 3]>>) {
        let n = positions.len();
        // Start already cruising at the preferred velocity (as robots meeting mid-mission do).
        let mut velocities: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let to_goal = vec3(goals[i]) - vec3(positions[i]);
                arr(if to_goal.norm() > 3.5 { to_goal.normalize() * 3.5 } else { to_goal })
            })
            .collect();
        let mut min_distance = f64::INFINITY;
        let mut trace = Vec::new();
        for _ in 0..steps {
            let agents: Vec<Agent> =
                (0..n).map(|i| Agent { position: positions[i], velocity: velocities[i], radius_m: radius, max_speed_m_s: 3.5 }).collect();
            let mut new_velocities = Vec::with_capacity(n);
            for i in 0..n {
                let others: Vec<Agent> = agents.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, a)| *a).collect();
                let to_goal = vec3(goals[i]) - vec3(positions[i]);
                let preferred = if to_goal.norm() > 3.5 { to_goal.normalize() * 3.5 } else { to_goal };
                new_velocities.push(orca_velocity(&agents[i], &others, arr(preferred), 5.0, dt));
            }
            for i in 0..n {
                velocities[i] = new_velocities[i];
                for k in 0..3 {
                    positions[i][k] += velocities[i][k] * dt;
                }
            }
            trace.push(positions.to_vec());
            for i in 0..n {
                for j in (i + 1)..n {
                    min_distance = min_distance.min((vec3(positions[i]) - vec3(positions[j])).norm());
                }
            }
        }
        let max_goal_error = (0..n).map(|i| (vec3(positions[i]) - vec3(goals[i])).norm()).fold(0.0, f64::max);
        (min_distance, max_goal_error, trace)
    }

    #[test]
    fn head_on_exact_sidesteps_reciprocally() {
        let mut positions = vec![[-15.0, 0.0, 10.0], [15.0, 0.0, 10.0]];
        let goals = vec![[15.0, 0.0, 10.0], [-15.0, 0.0, 10.0]];
        let (min_distance, goal_error, trace) = swap_simulation(&mut positions, &goals, 2.5, 400, 0.05);
        assert!(min_distance >= 5.0 - 0.05, "min distance {min_distance}");
        assert!(goal_error < 0.1, "goal error {goal_error}");
        // Reciprocal: the two paths are point mirrors about the meeting point at every step, and
        // both actually left the line (a real sidestep, not a stop).
        let mut largest_offset: f64 = 0.0;
        for step in &trace {
            for k in 0..3 {
                let centre = if k == 2 { 10.0 } else { 0.0 };
                assert_abs_diff_eq!(step[0][k] - centre, -(step[1][k] - centre), epsilon = 1e-9);
            }
            largest_offset = largest_offset.max(step[0][1].hypot(step[0][2] - 10.0));
        }
        assert!(largest_offset > 2.0, "sidestep {largest_offset}");
    }

    #[test]
    fn head_on_offset_sidesteps_to_opposite_sides() {
        let mut positions = vec![[-15.0, 0.1, 0.0], [15.0, -0.1, 0.0]];
        let goals = vec![[15.0, 0.1, 0.0], [-15.0, -0.1, 0.0]];
        let (min_distance, goal_error, trace) = swap_simulation(&mut positions, &goals, 2.5, 400, 0.05);
        assert!(min_distance >= 5.0 - 0.05, "min distance {min_distance}");
        assert!(goal_error < 0.1, "goal error {goal_error}");
        // The small initial offset decides the side: A passes on +y, B on −y, symmetrically.
        let max_a = trace.iter().map(|s| s[0][1]).fold(f64::MIN, f64::max);
        let min_b = trace.iter().map(|s| s[1][1]).fold(f64::MAX, f64::min);
        assert!(max_a > 2.0 && min_b < -2.0, "a {max_a} b {min_b}");
        assert_abs_diff_eq!(max_a, -min_b, epsilon = 1e-9);
    }

    fn circle_swap(n: usize) {
        let circle_radius = 20.0;
        let mut positions: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let angle = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                [circle_radius * angle.cos(), circle_radius * angle.sin(), 10.0]
            })
            .collect();
        let goals: Vec<[f64; 3]> = positions.iter().map(|p| [-p[0], -p[1], p[2]]).collect();
        let (min_distance, goal_error, _) = swap_simulation(&mut positions, &goals, 2.5, 1200, 0.05);
        // Tolerance 0.05 m (1 % of 2R): ORCA's guarantee is for the continuous motion over one
        // period with exact LP; the discrete integration and LP round-off cost a few mm.
        assert!(min_distance >= 5.0 - 0.05, "n={n}: min distance {min_distance}");
        assert!(goal_error < 0.5, "n={n}: goal error {goal_error}");
    }

    #[test]
    fn circle_swap_2() {
        circle_swap(2);
    }

    #[test]
    fn circle_swap_5() {
        circle_swap(5);
    }

    #[test]
    fn circle_swap_10() {
        circle_swap(10);
    }

    /// `n` agents on a circle of radius `circle_radius_m` at one altitude (10 m) swap sides
    /// through its centre, each stepping ORCA within `vertical`. Returns the smallest centre
    /// distance, the largest final distance to goal and the largest |v_z| commanded.
    fn planar_crowd(n: usize, circle_radius_m: f64, vertical: VerticalLimit) -> (f64, f64, f64) {
        let (radius, dt, steps) = (2.5, 0.05, 2400);
        let mut positions: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let angle = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                [circle_radius_m * angle.cos(), circle_radius_m * angle.sin(), 10.0]
            })
            .collect();
        let goals: Vec<[f64; 3]> = positions.iter().map(|p| [-p[0], -p[1], p[2]]).collect();
        let preferred = |position: [f64; 3], goal: [f64; 3]| {
            let to_goal = vec3(goal) - vec3(position);
            arr(if to_goal.norm() > 3.5 { to_goal.normalize() * 3.5 } else { to_goal })
        };
        let mut velocities: Vec<[f64; 3]> = (0..n).map(|i| preferred(positions[i], goals[i])).collect();
        let mut solvers: Vec<OrcaSolver> = (0..n).map(|_| OrcaSolver::with_capacity(n).with_vertical_limit(vertical)).collect();
        let (mut min_distance, mut max_vz) = (f64::INFINITY, 0.0f64);
        for _ in 0..steps {
            let agents: Vec<Agent> =
                (0..n).map(|i| Agent { position: positions[i], velocity: velocities[i], radius_m: radius, max_speed_m_s: 3.5 }).collect();
            for i in 0..n {
                let others: Vec<Agent> = agents.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, a)| *a).collect();
                velocities[i] = solvers[i].velocity(&agents[i], &others, preferred(positions[i], goals[i]), 5.0, dt);
                max_vz = max_vz.max(velocities[i][2].abs());
            }
            for i in 0..n {
                for k in 0..3 {
                    positions[i][k] += velocities[i][k] * dt;
                }
            }
            for i in 0..n {
                for j in (i + 1)..n {
                    min_distance = min_distance.min((vec3(positions[i]) - vec3(positions[j])).norm());
                }
            }
        }
        let goal_error = (0..n).map(|i| (vec3(positions[i]) - vec3(goals[i])).norm()).fold(0.0, f64::max);
        (min_distance, goal_error, max_vz)
    }

    /// Dense planar crowds (8 robots on a 12 m circle, 12 on a 20 m one, 9.2 and 10.4 m from
    /// their neighbours, all at one altitude) swapping sides through the centre, where the
    /// half-spaces have no common point: with the vertical limit no |v_z| exceeds it, nobody
    /// collides and everybody arrives.
    #[test]
    fn dense_planar_crowds_are_resolved_horizontally_within_the_vertical_limit() {
        let limit = VerticalLimit { max_vertical_speed_m_s: 1.5, max_vertical_deviation_m_s: 0.5 };
        for (n, circle_radius_m) in [(8, 12.0), (12, 20.0)] {
            let (min_distance, goal_error, max_vz) = planar_crowd(n, circle_radius_m, limit);
            assert!(max_vz <= limit.max_vertical_speed_m_s + 1e-9, "n={n}: |vz| up to {max_vz}");
            assert!(min_distance >= 5.0 - 0.05, "n={n}: min distance {min_distance}");
            assert!(goal_error < 0.5, "n={n}: goal error {goal_error}");
        }
    }

    #[test]
    fn the_vertical_limit_changes_nothing_when_orca_need_not_act() {
        let limit = VerticalLimit { max_vertical_speed_m_s: 1.5, max_vertical_deviation_m_s: 0.5 };
        let mut solver = OrcaSolver::default().with_vertical_limit(limit);
        let own = Agent { position: [0.0; 3], velocity: [0.0, 0.0, 3.0], radius_m: 2.5, max_speed_m_s: 3.5 };
        let far = Agent { position: [40.0, 0.0, 0.0], velocity: [0.0; 3], radius_m: 2.5, max_speed_m_s: 3.5 };
        // a 3 m/s climb with a teammate far away, and with none: the preferred velocity itself
        assert_eq!(solver.velocity(&own, &[far], [0.0, 0.0, 3.0], 5.0, 0.02), [0.0, 0.0, 3.0]);
        assert_eq!(solver.velocity(&own, &[], [0.0, 0.0, 3.0], 5.0, 0.02), [0.0, 0.0, 3.0]);
        // a teammate straight above in the way of the climb: ORCA acts within [0, 1.5] m/s,
        // slowing the climb (the slab may stop it) and never diving
        let above = Agent { position: [0.0, 0.0, 6.0], velocity: [0.0; 3], radius_m: 2.5, max_speed_m_s: 3.5 };
        let v = solver.velocity(&own, &[above], [0.0, 0.0, 3.0], 5.0, 0.02);
        assert!((-1e-9..=1.5 + 1e-9).contains(&v[2]), "{v:?}");
    }

    fn finite_vec(range: f64) -> impl Strategy<Value = [f64; 3]> {
        [-range..range, -range..range, -range..range]
    }

    proptest! {
        #[test]
        fn result_within_speed_and_satisfies_feasible_planes(
            others in proptest::collection::vec((finite_vec(30.0), finite_vec(4.0)), 0..10),
            own_velocity in finite_vec(3.0),
            preferred in finite_vec(6.0),
        ) {
            let own = agent([0.0; 3], own_velocity, 1.0);
            let neighbours: Vec<Agent> = others.iter().map(|(p, v)| agent(*p, *v, 1.0)).collect();
            let v = orca_velocity(&own, &neighbours, preferred, 3.0, 0.05);
            prop_assert!(v.iter().all(|c| c.is_finite()));
            prop_assert!(vec3(v).norm() <= 3.5 * (1.0 + 1e-9));
            // If the LP cascade succeeded the answer must satisfy every half-space.
            let planes = orca_half_spaces(&own, &neighbours, 3.0, 0.05);
            let mut internal = Vec::new();
            collect_planes(&own, &neighbours, 3.0, 0.05, &mut internal);
            let mut r = Vector3::zeros();
            if linear_program3(&internal, 3.5, &vec3(preferred), false, &mut r) == internal.len() {
                for h in &planes {
                    let violation = (vec3(h.point) - vec3(v)).dot(&vec3(h.normal));
                    prop_assert!(violation <= 1e-9, "violation {}", violation);
                }
            }
        }

        #[test]
        fn preferred_is_kept_when_it_is_permitted(
            others in proptest::collection::vec((finite_vec(30.0), finite_vec(4.0)), 1..6),
            preferred in finite_vec(2.0),
        ) {
            let own = agent([0.0; 3], preferred, 1.0);
            let neighbours: Vec<Agent> = others.iter().map(|(p, v)| agent(*p, *v, 1.0)).collect();
            let planes = orca_half_spaces(&own, &neighbours, 3.0, 0.05);
            let permitted = planes.iter().all(|h| (vec3(h.point) - vec3(preferred)).dot(&vec3(h.normal)) <= 0.0);
            let v = orca_velocity(&own, &neighbours, preferred, 3.0, 0.05);
            if permitted && vec3(preferred).norm() <= 3.5 {
                for k in 0..3 { prop_assert!((v[k] - preferred[k]).abs() < 1e-12); }
            }
        }
    }
}
