//! `analytic_surface`: exact geometry of a smooth convex shape (sphere, ellipsoid, capsule,
//! superellipsoid, egg), turned by three angles, seen by the orthographic camera, for
//! controlled tests.
//!
//! Each pixel centre's ray along z is traced through the shape's implicit function: along the
//! ray, a convex function negative exactly inside the shape is minimised (golden section),
//! which finds a point inside whenever the ray hits, and bisection from that point to either
//! end of the ray finds the front and back crossings. An unrotated sphere or ellipsoid keeps
//! its closed form, and a shape turned only in the image plane (every shape is symmetric in
//! its own z) gets the exactly mirrored back.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Grid, MaskValue, Node, NodeError, NormalMap, ParamSpec, Params, PortSpec, RunContext, Surface, Value,
    ValueType,
};
use glam::{DMat3, DVec3};
use rayon::prelude::*;
use serde::Deserialize;

pub struct AnalyticSurface;

/// Largest side accepted, in pixels.
const MAX_SIDE: i64 = 8192;
/// Accepted superellipsoid exponents.
const EXPONENT_RANGE: (f64, f64) = (2.0, 50.0);
/// Accepted egg parameters: the egg is convex for k < 1, where its narrow end becomes a cone's
/// point; at 0.8 the narrow tip's radius of curvature is a fifth of the ellipsoid's.
const EGG_RANGE: (f64, f64) = (0.0, 0.8);
/// A ray whose chord through the shape is shorter than this (mm) grazes it and misses.
const MIN_CHORD: f64 = 1e-6;
/// Width (mm) at which the search for a point inside and the bisection of the surface
/// crossings stop.
const TOLERANCE: f64 = 1e-11;

const SHAPES: &[&str] = &["sphere", "ellipsoid", "capsule", "superellipsoid", "egg"];

#[derive(Deserialize)]
struct P {
    shape: String,
    radii: Vec<f64>,
    exponent: f64,
    egg: f64,
    rotation: Vec<f64>,
    width: i64,
    height: i64,
    mm_per_pixel: f64,
}

/// An axis-aligned ellipsoid (a sphere when the radii agree) on a width x height grid of `ps`
/// mm pixels: the report's spheres.
pub(crate) struct Spec {
    pub radii: [f64; 3],
    pub width: usize,
    pub height: usize,
    pub ps: f64,
}

/// A shape in its own frame, centred at the origin, sizes in mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Shape {
    /// Semi-axes (a, b, c): (x/a)^2 + (y/b)^2 + (z/c)^2 = 1 (a sphere when they agree).
    Ellipsoid([f64; 3]),
    /// The points within `radius` of the segment |x| <= half_length - radius on the x axis.
    Capsule { half_length: f64, radius: f64 },
    /// |x/a|^p + |y/b|^p + |z/c|^p = 1.
    Superellipsoid { radii: [f64; 3], exponent: f64 },
    /// (x/a)^2 + ((y/b)^2 + (z/c)^2) / (1 + k x/a) = 1 for |x| <= a: an ellipsoid for k = 0,
    /// blunter at +x and narrower at -x as k grows.
    Egg { radii: [f64; 3], k: f64 },
}

/// A shape turned by `rotation` degrees on a width x height grid of `ps` mm pixels.
pub(crate) struct Scene {
    pub shape: Shape,
    pub rotation: [f64; 3],
    pub width: usize,
    pub height: usize,
    pub ps: f64,
}

fn decode(params: &Params) -> Result<Scene, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let radii = super::vec3_param("radii", &p.radii)?;
    let rotation = super::vec3_param("rotation", &p.rotation)?;
    if !rotation.iter().all(|r| r.is_finite()) {
        return Err(NodeError::param("rotation", format!("needs three finite angles in degrees, got {rotation:?}")));
    }
    if !(p.exponent.is_finite() && (EXPONENT_RANGE.0..=EXPONENT_RANGE.1).contains(&p.exponent)) {
        return Err(NodeError::param(
            "exponent",
            format!("must be between {} and {}, got {}", EXPONENT_RANGE.0, EXPONENT_RANGE.1, p.exponent),
        ));
    }
    if !(p.egg.is_finite() && (EGG_RANGE.0..=EGG_RANGE.1).contains(&p.egg)) {
        return Err(NodeError::param(
            "egg",
            format!(
                "must be between {} (an ellipsoid) and {} (the most pointed egg), got {}",
                EGG_RANGE.0, EGG_RANGE.1, p.egg
            ),
        ));
    }
    let positive = |used: &[usize]| used.iter().all(|&i| radii[i].is_finite() && radii[i] > 0.0);
    let shape = match p.shape.as_str() {
        "sphere" if positive(&[0]) => Shape::Ellipsoid([radii[0]; 3]),
        "sphere" => return Err(NodeError::param("radii", "x must be finite and > 0 (a sphere's radius)")),
        "capsule" if !positive(&[0, 1]) => {
            return Err(NodeError::param("radii", "x (half-length) and y (radius) must be finite and > 0"))
        }
        "capsule" if radii[0] < radii[1] => {
            return Err(NodeError::param(
                "radii",
                format!(
                    "a capsule needs x (half-length, tip to centre) >= y (radius), got {} < {}",
                    radii[0], radii[1]
                ),
            ))
        }
        "capsule" => Shape::Capsule { half_length: radii[0], radius: radii[1] },
        _ if SHAPES.contains(&p.shape.as_str()) && !positive(&[0, 1, 2]) => {
            return Err(NodeError::param("radii", "must be finite and > 0"))
        }
        "ellipsoid" => Shape::Ellipsoid(radii),
        "superellipsoid" => Shape::Superellipsoid { radii, exponent: p.exponent },
        "egg" => Shape::Egg { radii, k: p.egg },
        other => {
            let names = SHAPES.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ");
            return Err(NodeError::param("shape", format!("unknown shape {other:?}; use one of {names}")));
        }
    };
    for (name, v) in [("width", p.width), ("height", p.height)] {
        if !(1..=MAX_SIDE).contains(&v) {
            return Err(NodeError::param(name, format!("must be between 1 and {MAX_SIDE} pixels, got {v}")));
        }
    }
    if !(p.mm_per_pixel.is_finite() && p.mm_per_pixel > 0.0) {
        return Err(NodeError::param("mm_per_pixel", format!("must be > 0, got {}", p.mm_per_pixel)));
    }
    Ok(Scene { shape, rotation, width: p.width as usize, height: p.height as usize, ps: p.mm_per_pixel })
}

impl Shape {
    fn name(&self) -> &'static str {
        match self {
            Shape::Ellipsoid(r) if r[0] == r[1] && r[1] == r[2] => "sphere",
            Shape::Ellipsoid(_) => "ellipsoid",
            Shape::Capsule { .. } => "capsule",
            Shape::Superellipsoid { .. } => "superellipsoid",
            Shape::Egg { .. } => "egg",
        }
    }

    /// The radius of a ball about the origin that holds the shape.
    fn bound(&self) -> f64 {
        match *self {
            Shape::Ellipsoid(r) => r[0].max(r[1]).max(r[2]),
            Shape::Capsule { half_length, .. } => half_length,
            Shape::Superellipsoid { radii: r, .. } => (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt(),
            // (1 + k s)(1 - s^2) <= 1 + k on |s| <= 1.
            Shape::Egg { radii: r, k } => (r[0] * r[0] + (1.0 + k) * r[1].max(r[2]).powi(2)).sqrt(),
        }
    }

    /// Whether `u` (shape frame) is strictly inside.
    fn inside(&self, u: DVec3) -> bool {
        match *self {
            Shape::Ellipsoid(r) => (u / DVec3::from(r)).length_squared() < 1.0,
            Shape::Capsule { half_length, radius } => {
                let l = half_length - radius;
                (u - DVec3::new(u.x.clamp(-l, l), 0.0, 0.0)).length_squared() < radius * radius
            }
            Shape::Superellipsoid { radii, exponent } => {
                (u / DVec3::from(radii)).abs().to_array().iter().map(|v| v.powf(exponent)).sum::<f64>() < 1.0
            }
            Shape::Egg { radii, k } => {
                let v = u / DVec3::from(radii);
                v.x.abs() < 1.0 && v.y * v.y + v.z * v.z < egg_profile(k, v.x)
            }
        }
    }

    /// A convex function of `u`, negative exactly inside, for the search of a point inside
    /// on a ray. The egg's is convex only on its slab |x| <= a (see `slab`).
    fn convex(&self, u: DVec3) -> f64 {
        match *self {
            Shape::Ellipsoid(r) => (u / DVec3::from(r)).length_squared() - 1.0,
            Shape::Capsule { half_length, radius } => {
                let l = half_length - radius;
                (u - DVec3::new(u.x.clamp(-l, l), 0.0, 0.0)).length() - radius
            }
            // The p-norm, scaled by its largest term so that no power overflows.
            Shape::Superellipsoid { radii, exponent } => {
                let v = (u / DVec3::from(radii)).abs();
                let m = v.max_element();
                if m == 0.0 {
                    return -1.0;
                }
                m * (v / m).to_array().iter().map(|t| t.powf(exponent)).sum::<f64>().powf(1.0 / exponent) - 1.0
            }
            // sqrt(q) is a norm and the profile's root is concave (the egg's convexity).
            Shape::Egg { radii, k } => {
                let v = u / DVec3::from(radii);
                (v.y * v.y + v.z * v.z).sqrt() - egg_profile(k, v.x).max(0.0).sqrt()
            }
        }
    }

    /// Half-width along the shape's x of the slab outside which `convex` is not used.
    fn slab(&self) -> Option<f64> {
        match *self {
            Shape::Egg { radii, .. } => Some(radii[0]),
            _ => None,
        }
    }

    /// The gradient of the shape's implicit function at a surface point `u`: the outward
    /// normal, not normalised.
    fn gradient(&self, u: DVec3) -> DVec3 {
        match *self {
            Shape::Ellipsoid(r) => u / (DVec3::from(r) * DVec3::from(r)),
            Shape::Capsule { half_length, radius } => {
                let l = half_length - radius;
                u - DVec3::new(u.x.clamp(-l, l), 0.0, 0.0)
            }
            Shape::Superellipsoid { radii, exponent } => {
                let r = DVec3::from(radii);
                let v = u / r;
                DVec3::from(v.to_array().map(|t| t.signum() * t.abs().powf(exponent - 1.0))) / r
            }
            // Of (y/b)^2 + (z/c)^2 - (1 + k s)(1 - s^2), s = x/a.
            Shape::Egg { radii, k } => {
                let r = DVec3::from(radii);
                let s = u.x / r.x;
                DVec3::new(-(k - 2.0 * s - 3.0 * k * s * s) / r.x, 2.0 * u.y / (r.y * r.y), 2.0 * u.z / (r.z * r.z))
            }
        }
    }
}

/// The egg's squared cross-section radius at s = x/a, in units of (b, c): (1 + k s)(1 - s^2).
fn egg_profile(k: f64, s: f64) -> f64 {
    (1.0 + k * s) * (1.0 - s * s)
}

/// What one pixel's ray meets: depths (mm) and unit outward normals in the camera frame.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    pub front: f64,
    pub back: f64,
    pub front_normal: [f64; 3],
    pub back_normal: [f64; 3],
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    /// An unrotated ellipsoid or any sphere: the closed form, back mirrored.
    Closed([f64; 3]),
    /// Turned only about z: the front by bisection from z = 0, back mirrored.
    Mirrored,
    /// Any other orientation: both crossings traced.
    General,
}

/// Traces the rays of a scene.
pub(crate) struct Tracer {
    shape: Shape,
    /// Shape frame to camera frame, and back.
    to_camera: DMat3,
    to_shape: DMat3,
    /// Radius of a ball about the origin that holds the shape with room to spare.
    bound: f64,
    mode: Mode,
}

impl Tracer {
    pub(crate) fn new(shape: Shape, rotation: [f64; 3]) -> Self {
        let [rx, ry, rz] = rotation.map(f64::to_radians);
        let to_camera = DMat3::from_rotation_z(rz) * DMat3::from_rotation_y(ry) * DMat3::from_rotation_x(rx);
        let mode = match shape {
            Shape::Ellipsoid(r) if rotation == [0.0; 3] || (r[0] == r[1] && r[1] == r[2]) => Mode::Closed(r),
            _ if rotation[0] == 0.0 && rotation[1] == 0.0 => Mode::Mirrored,
            _ => Mode::General,
        };
        Tracer { shape, to_camera, to_shape: to_camera.transpose(), bound: shape.bound() * (1.0 + 1e-3) + 1e-3, mode }
    }

    /// Trace both crossings whatever the orientation (tests compare it with the other modes).
    #[cfg(test)]
    fn general(mut self) -> Self {
        self.mode = Mode::General;
        self
    }

    fn mirrored(&self) -> bool {
        self.mode != Mode::General
    }

    /// The unit outward normal at the camera-frame point (x, y, z) of the surface.
    fn normal(&self, x: f64, y: f64, z: f64) -> DVec3 {
        (self.to_camera * self.shape.gradient(self.to_shape * DVec3::new(x, y, z))).normalize()
    }

    /// The ray through the pixel centre (x, y), or None where it misses or grazes the shape.
    pub(crate) fn hit(&self, x: f64, y: f64) -> Option<Hit> {
        if let Mode::Closed([a, b, c]) = self.mode {
            // Today's closed form, kept to the bit: pixel centres strictly inside the silhouette.
            let s = 1.0 - (x / a).powi(2) - (y / b).powi(2);
            if s <= 0.0 {
                return None;
            }
            let z = c * s.sqrt();
            let n = [x / (a * a), y / (b * b), z / (c * c)];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            let n = n.map(|v| v / len);
            return Some(Hit { front: z, back: -z, front_normal: n, back_normal: [n[0], n[1], -n[2]] });
        }
        let r2 = x * x + y * y;
        if r2 >= self.bound * self.bound {
            return None;
        }
        // Along the ray the shape-frame point is o + t d, t = z in the camera frame, and
        // t = +-h is outside the bounding ball.
        let h = (self.bound * self.bound - r2).sqrt();
        let o = self.to_shape * DVec3::new(x, y, 0.0);
        let d = self.to_shape * DVec3::Z;
        let inside = |t: f64| self.shape.inside(o + t * d);
        let (back, front) = if self.mode == Mode::Mirrored {
            // The shape is symmetric in z, so z = 0 is the deepest point of the ray.
            if !inside(0.0) {
                return None;
            }
            let front = crossing(inside, 0.0, h);
            (-front, front)
        } else {
            let (mut lo, mut hi) = (-h, h);
            if let Some(half) = self.shape.slab() {
                if d.x != 0.0 {
                    let (t0, t1) = ((-half - o.x) / d.x, (half - o.x) / d.x);
                    (lo, hi) = (lo.max(t0.min(t1)), hi.min(t0.max(t1)));
                } else if o.x.abs() >= half {
                    return None;
                }
                if lo >= hi {
                    return None;
                }
            }
            let start = inside_point(|t| self.shape.convex(o + t * d), inside, lo, hi)?;
            (crossing(inside, start, -h), crossing(inside, start, h))
        };
        if front - back < MIN_CHORD {
            return None;
        }
        let mut nf = self.normal(x, y, front);
        let mut nb = if self.mode == Mode::Mirrored { DVec3::new(nf.x, nf.y, -nf.z) } else { self.normal(x, y, back) };
        // The exit point of a convex body faces the camera, the entry point away from it;
        // only rounding on a grazing ray could say otherwise.
        if nf.z < 0.0 {
            nf = DVec3::new(nf.x, nf.y, 0.0).normalize();
        }
        if nb.z > 0.0 {
            nb = DVec3::new(nb.x, nb.y, 0.0).normalize();
        }
        Some(Hit { front, back, front_normal: nf.to_array(), back_normal: nb.to_array() })
    }
}

/// A point of [a, b] inside the shape, if any: golden-section search for the minimum of
/// `convex`, a convex function negative inside, stopping at the first point `inside` accepts.
fn inside_point(convex: impl Fn(f64) -> f64, inside: impl Fn(f64) -> bool, mut a: f64, mut b: f64) -> Option<f64> {
    const INV_PHI: f64 = 0.618_033_988_749_894_8;
    let found = |t: f64, f: f64| f < 0.0 && inside(t);
    let (mut c, mut d) = (b - INV_PHI * (b - a), a + INV_PHI * (b - a));
    let (mut fc, mut fd) = (convex(c), convex(d));
    for _ in 0..200 {
        if found(c, fc) {
            return Some(c);
        }
        if found(d, fd) {
            return Some(d);
        }
        if b - a <= TOLERANCE {
            break;
        }
        if fc < fd {
            (b, d, fd) = (d, c, fc);
            c = b - INV_PHI * (b - a);
            fc = convex(c);
        } else {
            (a, c, fc) = (c, d, fd);
            d = a + INV_PHI * (b - a);
            fd = convex(d);
        }
    }
    let t = if fc < fd { c } else { d };
    inside(t).then_some(t)
}

/// The surface crossing between `inside` (a point inside) and `outside`, by bisection.
fn crossing(is_inside: impl Fn(f64) -> bool, mut inside: f64, mut outside: f64) -> f64 {
    for _ in 0..200 {
        let m = 0.5 * (inside + outside);
        if (inside - outside).abs() <= TOLERANCE || m == inside || m == outside {
            break;
        }
        if is_inside(m) {
            inside = m;
        } else {
            outside = m;
        }
    }
    0.5 * (inside + outside)
}

/// The surface of an axis-aligned ellipsoid: mask = pixel centres strictly inside the
/// silhouette x^2/a^2 + y^2/b^2 < 1, depth z = c sqrt(1 - x^2/a^2 - y^2/b^2), normal along
/// (x/a^2, y/b^2, z/c^2), back mirrored.
pub(crate) fn build(spec: &Spec) -> Surface {
    build_scene(&Scene {
        shape: Shape::Ellipsoid(spec.radii),
        rotation: [0.0; 3],
        width: spec.width,
        height: spec.height,
        ps: spec.ps,
    })
}

pub(crate) fn build_scene(scene: &Scene) -> Surface {
    trace(scene, &Tracer::new(scene.shape, scene.rotation))
}

fn trace(scene: &Scene, tracer: &Tracer) -> Surface {
    let (w, h) = (scene.width, scene.height);
    let mut mask = Grid::filled(w, h, false);
    let hits: Vec<Option<Hit>> = (0..w * h)
        .into_par_iter()
        .map(|p| {
            let [x, y] = mask.pixel_center(p, scene.ps);
            tracer.hit(x, y)
        })
        .collect();
    let mut depth = [Grid::filled(w, h, 0f32), Grid::filled(w, h, 0f32)];
    let mut normals = [Grid::filled(w, h, [0f32; 3]), Grid::filled(w, h, [0f32; 3])];
    for (p, hit) in hits.iter().enumerate() {
        let Some(hit) = hit else { continue };
        mask.data[p] = true;
        depth[0].data[p] = hit.front as f32;
        depth[1].data[p] = hit.back as f32;
        normals[0].data[p] = hit.front_normal.map(|v| v as f32);
        normals[1].data[p] = hit.back_normal.map(|v| v as f32);
    }
    let [front_depth, back_depth] = depth;
    let [front_normals, back_normals] = normals.map(NormalMap);
    if tracer.mirrored() {
        return Surface::mirrored(DistanceUnit::Mm, scene.ps, mask, front_depth, front_normals);
    }
    Surface { unit: DistanceUnit::Mm, pixel_size: scene.ps, mask, front_depth, front_normals, back_depth, back_normals }
}

/// An error unless the object stays off the image's border pixels (`hit(p)`: whether pixel
/// p is on the object).
fn check_border(scene: &Scene, hit: impl Fn(usize) -> bool) -> Result<(), NodeError> {
    let (w, h) = (scene.width, scene.height);
    let border = (0..w).flat_map(|c| [c, (h - 1) * w + c]).chain((0..h).flat_map(|r| [r * w, r * w + w - 1]));
    for p in border {
        if hit(p) {
            return Err(NodeError::new(format!(
                "the {} reaches the border of the {w} x {h} image of {} mm pixels (pixel row {}, col {}); \
                 enlarge `width`/`height` or `mm_per_pixel`",
                scene.shape.name(),
                scene.ps,
                p / w,
                p % w
            )));
        }
    }
    Ok(())
}

impl Node for AnalyticSurface {
    fn kind(&self) -> &'static str {
        "analytic_surface"
    }

    fn doc(&self) -> &'static str {
        "Exact geometry of a smooth convex shape in mm, seen by an orthographic camera looking down -z on \
         a width x height grid of mm_per_pixel pixels. In the shape's own frame, centred at the origin: \
         `sphere` (radius radii.x); `ellipsoid` (semi-axes radii); `capsule` (a cylinder of radius radii.y \
         along x with hemispherical caps, half-length radii.x >= radii.y from centre to tip); `superellipsoid` \
         (|x/a|^p + |y/b|^p + |z/c|^p = 1, (a, b, c) = radii, p = exponent in [2, 50]: 2 an ellipsoid, 4 a \
         soap bar, 50 a box with rounded edges); `egg` (x^2/a^2 + (y^2/b^2 + z^2/c^2) / (1 + k x/a) = 1, \
         |x| <= a, k = egg in [0, 0.8]: 0 an ellipsoid, larger blunter at +x and more pointed at -x). The \
         shape is then turned by `rotation` (degrees) about the camera's x axis, then y, then z, each \
         right-handed: x tilts +y towards the camera, y tilts +x away from it, z turns the shape \
         counter-clockwise in the image (a sphere ignores it). Each pixel centre's ray along z gives the \
         front (largest z) and back (smallest z) surface points and the implicit function's unit \
         gradients there; a ray with a chord under 1e-6 mm misses. Without x and y rotation the back is \
         the front mirrored through z = 0, exactly. The object must stay off the image's border pixels."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(2, &[crate::pairs::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output("surface", ValueType::Surface, "front and back geometry, in mm"),
            PortSpec::output("matte", ValueType::Mask, "the object's pixels"),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::choice("shape", SHAPES, "sphere", "sphere, ellipsoid, capsule, superellipsoid or egg"),
            ParamSpec::vec3(
                "radii",
                [10.0, 10.0, 10.0],
                "mm: semi-axes along the shape's x, y, z (a sphere uses x; a capsule: x half-length, y radius)",
            ),
            ParamSpec::float("exponent", 4.0, "superellipsoid exponent p in [2, 50] (2 = ellipsoid)"),
            ParamSpec::float("egg", 0.3, "egg asymmetry k in [0, 0.8] (0 = ellipsoid, the blunt end at +x)"),
            ParamSpec::vec3("rotation", [0.0, 0.0, 0.0], "degrees about the camera's x, then y, then z axis"),
            ParamSpec::int("width", 200, "image width in pixels"),
            ParamSpec::int("height", 200, "image height in pixels"),
            ParamSpec::float("mm_per_pixel", 0.14, "side of one pixel in mm"),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let scene = decode(params)?;
        let tracer = Tracer::new(scene.shape, scene.rotation);
        let grid = Grid::filled(scene.width, scene.height, ());
        check_border(&scene, |p| {
            let [x, y] = grid.pixel_center(p, scene.ps);
            tracer.hit(x, y).is_some()
        })
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let scene = decode(ctx.params)?;
        let surface = build_scene(&scene);
        check_border(&scene, |p| surface.mask.data[p])?;
        if !surface.mask.data.contains(&true) {
            return Err(NodeError::new(format!(
                "the {} covers no pixel centre of the {} x {} image; enlarge `radii` or lower `mm_per_pixel`",
                scene.shape.name(),
                scene.width,
                scene.height
            )));
        }
        let matte = MaskValue(surface.mask.clone());
        Ok(Outputs::from([("surface".to_string(), Value::Surface(surface)), ("matte".to_string(), Value::Mask(matte))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::{int, num, params, run, string, vec3};

    fn surface(overrides: &[(&str, ron::Value)]) -> Surface {
        let out = run(&AnalyticSurface, overrides, vec![]).unwrap();
        let Value::Surface(s) = &out["surface"] else { panic!("not a surface") };
        let Value::Mask(m) = &out["matte"] else { panic!("not a mask") };
        assert_eq!(m.0, s.mask);
        s.clone()
    }

    #[test]
    fn sphere_normals_are_unit_and_depth_is_the_hemisphere() {
        let s = surface(&[]);
        assert_eq!((s.width(), s.height(), s.unit, s.pixel_size), (200, 200, DistanceUnit::Mm, 0.14));
        let mut count = 0;
        for p in 0..s.mask.len() {
            let [x, y] = s.mask.pixel_center(p, 0.14);
            let inside = x * x + y * y < 100.0;
            assert_eq!(s.mask.data[p], inside);
            if !inside {
                assert_eq!(s.front_depth.data[p], 0.0);
                continue;
            }
            count += 1;
            let z = (100.0 - x * x - y * y).sqrt();
            assert!((s.front_depth.data[p] as f64 - z).abs() < 1e-5);
            assert_eq!(s.back_depth.data[p], -s.front_depth.data[p]);
            let n = s.front_normals.data[p].map(|v| v as f64);
            assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-6);
            assert!((n[0] - x / 10.0).abs() < 1e-6 && (n[2] - z / 10.0).abs() < 1e-6);
            assert_eq!(s.back_normals.data[p][2], -s.front_normals.data[p][2]);
        }
        // About pi R^2 / ps^2 pixels.
        let expect = std::f64::consts::PI * 100.0 / 0.0196;
        assert!((count as f64 - expect).abs() < 0.01 * expect, "{count}");
    }

    #[test]
    fn ellipsoid_normals_are_the_gradient_of_its_implicit_form() {
        let s = surface(&[
            ("shape", string("ellipsoid")),
            ("radii", vec3([6.0, 4.0, 3.0])),
            ("width", int(90)),
            ("height", int(70)),
            ("mm_per_pixel", num(0.15)),
        ]);
        for p in (0..s.mask.len()).filter(|&p| s.mask.data[p]) {
            let [x, y] = s.mask.pixel_center(p, 0.15);
            let z = s.front_depth.data[p] as f64;
            assert!(((x / 6.0).powi(2) + (y / 4.0).powi(2) + (z / 3.0).powi(2) - 1.0).abs() < 1e-5);
            let n = s.front_normals.data[p].map(|v| v as f64);
            let g = [x / 36.0, y / 16.0, z / 9.0];
            let gl = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            for d in 0..3 {
                assert!((n[d] - g[d] / gl).abs() < 1e-5);
            }
        }
        assert!(s.mask.data.iter().filter(|&&m| m).count() > 3000);
    }

    /// Version 1 of this node, verbatim: the closed form an unrotated sphere or ellipsoid keeps.
    fn version_1(radii: [f64; 3], w: usize, h: usize, ps: f64) -> Surface {
        let [a, b, c] = radii;
        let mut mask = Grid::filled(w, h, false);
        let mut depth = Grid::filled(w, h, 0f32);
        let mut normals = Grid::filled(w, h, [0f32; 3]);
        for p in 0..w * h {
            let [x, y] = mask.pixel_center(p, ps);
            let s = 1.0 - (x / a).powi(2) - (y / b).powi(2);
            if s > 0.0 {
                let z = c * s.sqrt();
                let n = [x / (a * a), y / (b * b), z / (c * c)];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                mask.data[p] = true;
                depth.data[p] = z as f32;
                normals.data[p] = [(n[0] / len) as f32, (n[1] / len) as f32, (n[2] / len) as f32];
            }
        }
        Surface::mirrored(DistanceUnit::Mm, ps, mask, depth, NormalMap(normals))
    }

    /// The largest difference between two surfaces' depths and normals; their masks must agree.
    fn difference(a: &Surface, b: &Surface) -> f64 {
        assert_eq!(a.mask, b.mask);
        let mut worst = 0f64;
        for p in (0..a.mask.len()).filter(|&p| a.mask.data[p]) {
            worst = worst
                .max((a.front_depth.data[p] - b.front_depth.data[p]).abs() as f64)
                .max((a.back_depth.data[p] - b.back_depth.data[p]).abs() as f64);
            for d in 0..3 {
                worst = worst
                    .max((a.front_normals.data[p][d] - b.front_normals.data[p][d]).abs() as f64)
                    .max((a.back_normals.data[p][d] - b.back_normals.data[p][d]).abs() as f64);
            }
        }
        worst
    }

    #[test]
    fn unrotated_spheres_and_ellipsoids_keep_version_1_values() {
        let cases = [
            ("sphere", [10.0; 3], 200, 200, 0.14, [0.0; 3]),
            ("sphere", [10.0, 3.0, 2.0], 160, 160, 0.14, [10.0, 20.0, 30.0]),
            ("ellipsoid", [12.0, 9.0, 8.0], 200, 160, 0.14, [0.0; 3]),
            ("ellipsoid", [6.0, 4.0, 3.0], 90, 70, 0.15, [0.0; 3]),
        ];
        for (shape, radii, w, h, ps, rotation) in cases {
            let s = surface(&[
                ("shape", string(shape)),
                ("radii", vec3(radii)),
                ("rotation", vec3(rotation)),
                ("width", int(w as i64)),
                ("height", int(h as i64)),
                ("mm_per_pixel", num(ps)),
            ]);
            let radii = if shape == "sphere" { [radii[0]; 3] } else { radii };
            let old = version_1(radii, w, h, ps);
            assert_eq!(s, old, "{shape} {radii:?}");
            assert_eq!(build(&Spec { radii, width: w, height: h, ps }), old);
            // The ray tracer, whatever the orientation, finds the closed form's surface.
            let scene = Scene { shape: Shape::Ellipsoid(radii), rotation: [0.0; 3], width: w, height: h, ps };
            let traced = trace(&scene, &Tracer::new(scene.shape, scene.rotation).general());
            let d = difference(&traced, &old);
            assert!(d < 1e-6, "{shape} {radii:?}: traced differs by {d}");
        }
    }

    /// A shape as the node's parameters give it.
    struct Case {
        shape: &'static str,
        radii: [f64; 3],
        exponent: f64,
        egg: f64,
        rotation: [f64; 3],
    }

    const fn case(shape: &'static str, radii: [f64; 3], exponent: f64, egg: f64, rotation: [f64; 3]) -> Case {
        Case { shape, radii, exponent, egg, rotation }
    }

    // Straight edges of the unrotated capsule fall midway between pixel centres.
    const N: i64 = 300;
    const PS: f64 = 0.1;

    const CASES: [Case; 10] = [
        case("capsule", [12.0, 4.0, 1.0], 4.0, 0.3, [0.0, 0.0, 40.0]),
        case("capsule", [12.0, 4.0, 1.0], 4.0, 0.3, [35.0, -20.0, 15.0]),
        case("capsule", [12.0, 12.0, 1.0], 4.0, 0.3, [35.0, -20.0, 15.0]),
        case("superellipsoid", [10.0, 7.0, 5.0], 4.0, 0.3, [20.0, 0.0, 25.0]),
        case("superellipsoid", [9.0, 6.0, 4.0], 50.0, 0.3, [30.0, 45.0, 10.0]),
        case("superellipsoid", [9.0, 6.0, 4.0], 2.0, 0.3, [10.0, 20.0, 30.0]),
        case("egg", [10.0, 6.0, 5.0], 4.0, 0.3, [30.0, 10.0, -20.0]),
        case("egg", [10.0, 6.0, 5.0], 4.0, 0.8, [-50.0, 70.0, 100.0]),
        case("egg", [10.0, 6.0, 5.0], 4.0, 0.0, [0.0, 90.0, 0.0]),
        case("ellipsoid", [11.0, 7.0, 4.0], 4.0, 0.3, [15.0, 40.0, 70.0]),
    ];

    fn overrides(c: &Case) -> Vec<(&'static str, ron::Value)> {
        vec![
            ("shape", string(c.shape)),
            ("radii", vec3(c.radii)),
            ("exponent", num(c.exponent)),
            ("egg", num(c.egg)),
            ("rotation", vec3(c.rotation)),
            ("width", int(N)),
            ("height", int(N)),
            ("mm_per_pixel", num(PS)),
        ]
    }

    fn scene(c: &Case) -> Scene {
        decode(&params(&AnalyticSurface, &overrides(c))).unwrap()
    }

    /// The shape's implicit equation, written out apart from the node: 0 on the surface,
    /// negative inside.
    fn implicit(shape: Shape, u: DVec3) -> f64 {
        match shape {
            Shape::Ellipsoid([a, b, c]) => (u.x / a).powi(2) + (u.y / b).powi(2) + (u.z / c).powi(2) - 1.0,
            Shape::Capsule { half_length, radius } => {
                let l = half_length - radius;
                let axis = u.x.clamp(-l, l);
                ((u.x - axis).powi(2) + u.y * u.y + u.z * u.z).sqrt() - radius
            }
            Shape::Superellipsoid { radii: [a, b, c], exponent: p } => {
                (u.x / a).abs().powf(p) + (u.y / b).abs().powf(p) + (u.z / c).abs().powf(p) - 1.0
            }
            Shape::Egg { radii: [a, b, c], k } => {
                let (s, q) = (u.x / a, (u.y / b).powi(2) + (u.z / c).powi(2));
                if s.abs() >= 1.0 {
                    s * s - 1.0 + q
                } else {
                    s * s + q / (1.0 + k * s) - 1.0
                }
            }
        }
    }

    fn unit(v: DVec3) -> DVec3 {
        v / v.length()
    }

    #[test]
    fn every_shape_turned_every_way_meets_its_implicit_equation() {
        for c in &CASES {
            let scene = scene(c);
            let tracer = Tracer::new(scene.shape, scene.rotation);
            let turned_in_plane = c.rotation[0] == 0.0 && c.rotation[1] == 0.0;
            assert_eq!(tracer.mode, if turned_in_plane { Mode::Mirrored } else { Mode::General });
            let s = surface(&overrides(c));
            let phi = |x: DVec3| implicit(scene.shape, tracer.to_shape * x);
            let label = format!("{} {:?} rotated {:?}", c.shape, c.radii, c.rotation);
            let mut count = 0;
            for p in 0..s.mask.len() {
                let [x, y] = s.mask.pixel_center(p, PS);
                let Some(hit) = tracer.hit(x, y) else {
                    assert!(!s.mask.data[p]);
                    // A silhouette pixel off the mask: nothing along its ray is inside.
                    let (row, col) = (p / s.width(), p % s.width());
                    let near = [(0, 1), (2, 1), (1, 0), (1, 2)].iter().any(|&(dr, dc)| {
                        let (r, cc) = ((row + dr).wrapping_sub(1), (col + dc).wrapping_sub(1));
                        r < s.height() && cc < s.width() && *s.mask.at(r, cc)
                    });
                    if near {
                        for i in 0..=4000 {
                            let z = -tracer.bound + 2.0 * tracer.bound * i as f64 / 4000.0;
                            assert!(phi(DVec3::new(x, y, z)) > -1e-6, "{label}: ray ({x}, {y}) enters at z {z}");
                        }
                    }
                    continue;
                };
                count += 1;
                assert!(s.mask.data[p]);
                assert_eq!(s.front_depth.data[p], hit.front as f32);
                assert_eq!(s.back_depth.data[p], hit.back as f32);
                assert_eq!(s.front_normals.data[p], hit.front_normal.map(|v| v as f32));
                assert_eq!(s.back_normals.data[p], hit.back_normal.map(|v| v as f32));
                assert!(hit.front - hit.back >= MIN_CHORD, "{label}");
                for (z, n, side) in [(hit.front, hit.front_normal, 1.0), (hit.back, hit.back_normal, -1.0)] {
                    let point = DVec3::new(x, y, z);
                    assert!(phi(point).abs() < 1e-6, "{label}: ({x}, {y}, {z}) is {} off", phi(point));
                    let n = DVec3::from(n);
                    assert!((n.length() - 1.0).abs() < 1e-12, "{label}");
                    let nf = DVec3::from(s.front_normals.data[p].map(|v| v as f64));
                    assert!((nf.length() - 1.0).abs() < 1e-6, "{label}");
                    assert!(side * n.z >= 0.0, "{label}: normal {n} at z {z}");
                    let e = 1e-5;
                    let fd = unit(DVec3::new(
                        phi(point + DVec3::X * e) - phi(point - DVec3::X * e),
                        phi(point + DVec3::Y * e) - phi(point - DVec3::Y * e),
                        phi(point + DVec3::Z * e) - phi(point - DVec3::Z * e),
                    ));
                    assert!((fd - n).length() < 1e-6, "{label}: normal {n}, finite differences {fd}");
                    // The crossings are the ray's ends in the shape: just beyond them is outside.
                    if side * n.z > 0.01 {
                        assert!(phi(point + DVec3::Z * side * 1e-7) > 0.0, "{label}");
                    }
                }
                assert!(s.front_normals.data[p][2] >= 0.0 && s.back_normals.data[p][2] <= 0.0, "{label}");
                assert!(s.front_depth.data[p] >= s.back_depth.data[p], "{label}");
                if hit.front - hit.back > 1e-3 {
                    assert!(phi(DVec3::new(x, y, 0.5 * (hit.front + hit.back))) < 0.0, "{label}");
                }
            }
            assert!(count > 1000, "{label}: {count} pixels");
        }
    }

    /// The point of the shape farthest along `d` (shape frame), from the shape's support
    /// function rather than its rays.
    fn support(shape: Shape, d: DVec3) -> DVec3 {
        match shape {
            Shape::Ellipsoid(r) => {
                let r2 = DVec3::from(r) * DVec3::from(r);
                r2 * d / (r2 * d * d).element_sum().sqrt()
            }
            Shape::Capsule { half_length, radius } => {
                DVec3::new((half_length - radius) * d.x.signum(), 0.0, 0.0) + radius * unit(d)
            }
            // Hoelder: on the unit p-ball the maximum of v.w is at v_i ~ sign(w_i) |w_i|^(1/(p-1)).
            Shape::Superellipsoid { radii, exponent: p } => {
                let r = DVec3::from(radii);
                let w = r * d;
                let v = DVec3::from(w.to_array().map(|t| t.signum() * t.abs().powf(1.0 / (p - 1.0))));
                let norm = v.to_array().iter().map(|t| t.abs().powf(p)).sum::<f64>().powf(1.0 / p);
                r * v / norm
            }
            // An affine image of a solid of revolution: maximise s e.x + rho(s) |e_yz| over s.
            Shape::Egg { radii, k } => {
                let r = DVec3::from(radii);
                let e = r * d;
                let side = (e.y * e.y + e.z * e.z).sqrt();
                let rho = |s: f64| ((1.0 + k * s) * (1.0 - s * s)).max(0.0).sqrt();
                let g = |s: f64| s * e.x + rho(s) * side;
                let (mut lo, mut hi) = (-1.0f64, 1.0f64);
                for _ in 0..200 {
                    let (m1, m2) = (lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0);
                    if g(m1) < g(m2) {
                        lo = m1;
                    } else {
                        hi = m2;
                    }
                }
                let s = 0.5 * (lo + hi);
                let across = if side > 0.0 { DVec3::new(0.0, e.y, e.z) / side } else { DVec3::ZERO };
                r * (DVec3::new(s, 0.0, 0.0) + rho(s) * across)
            }
        }
    }

    /// The silhouette's area (mm^2): the polygon of the support points in 4096 directions
    /// of the image plane.
    fn silhouette_area(shape: Shape, tracer: &Tracer) -> f64 {
        let n = 4096;
        let points: Vec<DVec3> = (0..n)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / n as f64;
                tracer.to_camera * support(shape, tracer.to_shape * DVec3::new(t.cos(), t.sin(), 0.0))
            })
            .collect();
        (0..n).map(|i| points[i].x * points[(i + 1) % n].y - points[(i + 1) % n].x * points[i].y).sum::<f64>() / 2.0
    }

    #[test]
    fn projected_areas_match_the_support_function_and_closed_forms() {
        let pi = std::f64::consts::PI;
        for c in CASES.iter().chain(&[
            case("capsule", [12.0, 4.0, 1.0], 4.0, 0.3, [0.0, 0.0, 0.0]),
            case("egg", [10.0, 6.0, 5.0], 4.0, 0.5, [0.0, 0.0, 30.0]),
            case("superellipsoid", [10.0, 7.0, 5.0], 8.0, 0.3, [0.0, 0.0, 0.0]),
        ]) {
            let scene = scene(c);
            let tracer = Tracer::new(scene.shape, scene.rotation);
            let pixels = surface(&overrides(c)).mask.data.iter().filter(|&&m| m).count() as f64 * PS * PS;
            let area = silhouette_area(scene.shape, &tracer);
            let label = format!("{} {:?} rotated {:?}", c.shape, c.radii, c.rotation);
            assert!((pixels / area - 1.0).abs() < 0.01, "{label}: {pixels} mm^2 of pixels, {area} mm^2");
            // Closed forms: a capsule seen side-on, an ellipsoid from any direction d.
            let closed = match scene.shape {
                Shape::Capsule { half_length, radius } if c.rotation[0] == 0.0 && c.rotation[1] == 0.0 => {
                    Some(4.0 * (half_length - radius) * radius + pi * radius * radius)
                }
                Shape::Ellipsoid([a, b, cc]) | Shape::Superellipsoid { radii: [a, b, cc], exponent: 2.0 } => {
                    let d = tracer.to_shape * DVec3::Z;
                    Some(pi * ((b * cc * d.x).powi(2) + (a * cc * d.y).powi(2) + (a * b * d.z).powi(2)).sqrt())
                }
                _ => None,
            };
            if let Some(closed) = closed {
                assert!((area / closed - 1.0).abs() < 1e-5, "{label}: support polygon {area}, closed form {closed}");
                assert!((pixels / closed - 1.0).abs() < 0.01, "{label}: {pixels} mm^2 of pixels, {closed} mm^2");
            }
        }
    }

    #[test]
    fn rotation_turns_about_the_camera_axes_x_then_y_then_z() {
        let capsule = |rotation: [f64; 3]| {
            surface(&[("shape", string("capsule")), ("radii", vec3([12.0, 4.0, 1.0])), ("rotation", vec3(rotation))])
        };
        let hit = |s: &Surface, x: f64, y: f64| {
            // The default 200 x 200 grid of 0.14 mm pixels.
            let (col, row) = ((x / 0.14 + 100.0) as usize, (100.0 - y / 0.14) as usize);
            s.mask.at(row, col).then(|| *s.front_depth.at(row, col))
        };
        // z: counter-clockwise in the image.
        let s = capsule([0.0, 0.0, 40.0]);
        let (c, sn) = (40f64.to_radians().cos(), 40f64.to_radians().sin());
        assert!(hit(&s, 8.0 * c, 8.0 * sn).is_some() && hit(&s, 8.0 * c, -8.0 * sn).is_none());
        // y: +x tilts away from the camera.
        let s = capsule([0.0, 30.0, 0.0]);
        assert!(hit(&s, 6.0, 0.0).unwrap() < hit(&s, -6.0, 0.0).unwrap());
        // x first, then y: the capsule's axis stays on x, then turns onto -z: seen end-on.
        let s = capsule([90.0, 90.0, 0.0]);
        let area = s.mask.data.iter().filter(|&&m| m).count() as f64 * 0.14 * 0.14;
        assert!((area / (std::f64::consts::PI * 16.0) - 1.0).abs() < 0.01, "{area}");
        // x: +y tilts towards the camera.
        let s = surface(&[
            ("shape", string("ellipsoid")),
            ("radii", vec3([5.0, 10.0, 3.0])),
            ("rotation", vec3([30.0, 0.0, 0.0])),
        ]);
        assert!(hit(&s, 0.0, 5.0).unwrap() > hit(&s, 0.0, -5.0).unwrap());
    }

    #[test]
    fn turned_in_the_image_plane_the_back_is_the_mirrored_front() {
        for c in [
            case("capsule", [12.0, 4.0, 1.0], 4.0, 0.3, [0.0, 0.0, 40.0]),
            case("superellipsoid", [10.0, 7.0, 5.0], 4.0, 0.3, [0.0, 0.0, 25.0]),
            case("superellipsoid", [9.0, 6.0, 4.0], 50.0, 0.3, [0.0, 0.0, 0.0]),
            case("egg", [10.0, 6.0, 5.0], 4.0, 0.6, [0.0, 0.0, -20.0]),
            case("ellipsoid", [11.0, 7.0, 4.0], 4.0, 0.3, [0.0, 0.0, 30.0]),
        ] {
            let scene = scene(&c);
            let s = surface(&overrides(&c));
            let mirrored =
                Surface::mirrored(DistanceUnit::Mm, PS, s.mask.clone(), s.front_depth.clone(), s.front_normals.clone());
            assert_eq!(s, mirrored);
            // Tracing both crossings finds the same surface.
            let traced = trace(&scene, &Tracer::new(scene.shape, scene.rotation).general());
            let d = difference(&traced, &s);
            assert!(d < 1e-6, "{} rotated {:?}: traced differs by {d}", c.shape, c.rotation);
        }
    }

    #[test]
    fn the_egg_profile_is_concave_so_the_egg_convex() {
        // sqrt(f) is concave where 2 f f'' - f'^2 <= 0, f(s) = (1 + k s)(1 - s^2).
        for i in 0..=16 {
            let k = EGG_RANGE.1 * i as f64 / 16.0;
            for j in 1..2000 {
                let s = -1.0 + j as f64 / 1000.0;
                let (f, f1, f2) = (egg_profile(k, s), k - 2.0 * s - 3.0 * k * s * s, -2.0 - 6.0 * k * s);
                assert!(2.0 * f * f2 - f1 * f1 < 0.0, "k {k} s {s}");
            }
        }
    }

    #[test]
    fn bad_parameters_are_refused_by_name() {
        let inf = f64::INFINITY;
        let cases: Vec<(&str, Vec<(&str, ron::Value)>)> = vec![
            ("width", vec![("width", int(0))]),
            ("height", vec![("height", int(100_000))]),
            ("mm_per_pixel", vec![("mm_per_pixel", num(0.0))]),
            ("radii", vec![("shape", string("ellipsoid")), ("radii", vec3([1.0, -1.0, 1.0]))]),
            ("radii", vec![("shape", string("sphere")), ("radii", vec3([0.0, 1.0, 1.0]))]),
            ("radii", vec![("shape", string("superellipsoid")), ("radii", vec3([1.0, 1.0, 0.0]))]),
            ("radii", vec![("shape", string("egg")), ("radii", vec3([1.0, inf, 1.0]))]),
            ("radii", vec![("shape", string("capsule")), ("radii", vec3([3.0, 4.0, 1.0]))]),
            ("radii", vec![("shape", string("capsule")), ("radii", vec3([3.0, 0.0, 1.0]))]),
            ("exponent", vec![("shape", string("superellipsoid")), ("exponent", num(1.5))]),
            ("exponent", vec![("exponent", num(51.0))]),
            ("egg", vec![("shape", string("egg")), ("egg", num(-0.1))]),
            ("egg", vec![("egg", num(0.9))]),
            ("rotation", vec![("rotation", vec3([0.0, inf, 0.0]))]),
        ];
        for (name, o) in cases {
            let e = AnalyticSurface.check_params(&params(&AnalyticSurface, &o)).unwrap_err();
            assert!(e.message.contains(&format!("parameter `{name}`")), "{name}: {e}");
        }
        // Too large for the image: refused before the run.
        for o in [
            vec![("radii", vec3([14.0; 3]))],
            vec![("shape", string("capsule")), ("radii", vec3([15.0, 3.0, 1.0])), ("rotation", vec3([0.0, 0.0, 10.0]))],
            vec![("shape", string("egg")), ("radii", vec3([16.0, 6.0, 6.0])), ("rotation", vec3([0.0, 30.0, 0.0]))],
        ] {
            let e = AnalyticSurface.check_params(&params(&AnalyticSurface, &o)).expect_err(&format!("{o:?}"));
            assert!(e.message.contains("border") && e.message.contains("`mm_per_pixel`"), "{e}");
            assert!(run(&AnalyticSurface, &o, vec![]).is_err());
        }
        // Too small to cover a pixel centre.
        let e = run(&AnalyticSurface, &[("radii", vec3([0.05; 3]))], vec![]).unwrap_err();
        assert!(e.message.contains("covers no pixel"), "{e}");
    }
}
