//! Ground-truth geometry for the report: the rest point and the CoP margin to the true support
//! polygon (the feet in contact), computed from the plant's truth, never from the controller.

use ipc_types::PlantTruth;
use keel_robot::{Geometry, Leg};

/// Midpoint of the ankles of the feet in contact (the one stance ankle in single support).
pub fn rest_point(t: &PlantTruth) -> [f64; 2] {
    let feet: Vec<&ipc_types::FootTruth> = t.feet.iter().filter(|f| f.in_contact != 0).collect();
    if feet.is_empty() {
        return [t.com_m[0], t.com_m[1]];
    }
    let n = feet.len() as f64;
    [
        feet.iter().map(|f| f.ankle_m[0]).sum::<f64>() / n,
        feet.iter().map(|f| f.ankle_m[1]).sum::<f64>() / n,
    ]
}

/// Signed distance of the true CoP to the boundary of the true support polygon, m. Written here
/// from scratch (hull and distance), not with the controller's polygon code, so that the report
/// scores the controller with geometry it did not write.
pub fn cop_margin(t: &PlantTruth, g: &Geometry) -> f64 {
    let mut corners = Vec::with_capacity(8);
    for (i, f) in t.feet.iter().enumerate() {
        if f.in_contact == 0 {
            continue;
        }
        let leg = if i == 0 { Leg::Left } else { Leg::Right };
        let [x0, x1, y0, y1] = g.sole.bounds(leg);
        // The sole's corners in the foot's frame, turned by the foot's heading.
        let (s, c) = f.yaw_rad.sin_cos();
        for (dx, dy) in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)] {
            corners.push([
                f.ankle_m[0] + c * dx - s * dy,
                f.ankle_m[1] + s * dx + c * dy,
            ]);
        }
    }
    signed_distance(&hull(corners), t.cop_m)
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// The convex hull of `points`, counter-clockwise, by Andrew's monotone chain.
fn hull(mut points: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    points.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    points.dedup();
    if points.len() < 3 {
        return points;
    }
    let mut lower: Vec<[f64; 2]> = Vec::new();
    for &p in &points {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], p) <= 0.0 {
            lower.pop();
        }
        lower.push(p);
    }
    let mut upper: Vec<[f64; 2]> = Vec::new();
    for &p in points.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], p) <= 0.0 {
            upper.pop();
        }
        upper.push(p);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let s = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - s * dx).hypot(p[1] - a[1] - s * dy)
}

/// Distance of `p` to the boundary of the counter-clockwise convex polygon `poly`, positive
/// inside; −∞ for no polygon (no foot on the ground).
fn signed_distance(poly: &[[f64; 2]], p: [f64; 2]) -> f64 {
    if poly.len() < 3 {
        return f64::NEG_INFINITY;
    }
    let edges = || (0..poly.len()).map(|i| (poly[i], poly[(i + 1) % poly.len()]));
    let d = edges()
        .map(|(a, b)| segment_distance(p, a, b))
        .fold(f64::INFINITY, f64::min);
    let inside = edges().all(|(a, b)| cross(a, b, p) >= 0.0);
    if inside { d } else { -d }
}

#[cfg(test)]
mod tests {
    use super::*;
    use keel_controller::support::ConvexPolygon;

    #[test]
    fn margin_of_a_unit_square_by_hand() {
        let sq = hull(vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0, 1.0],
            [0.0, 1.0],
            [0.5, 0.5],
        ]);
        assert_eq!(sq.len(), 4, "the inner point is not a corner: {sq:?}");
        assert!((signed_distance(&sq, [0.5, 0.5]) - 0.5).abs() < 1e-12);
        assert!((signed_distance(&sq, [0.5, 0.9]) - 0.1).abs() < 1e-12);
        assert!((signed_distance(&sq, [2.0, 0.5]) + 1.0).abs() < 1e-12);
        // Outside beyond a corner: the distance to the corner, not to an edge's line.
        assert!((signed_distance(&sq, [2.0, 2.0]) + 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn agrees_with_the_controllers_independent_polygon_on_two_feet() {
        // Two soles of the reference robot, one of them ahead: a hexagon.
        let g = keel_robot::RobotConfig::reference().geometry;
        let mut corners = Vec::new();
        for (leg, ankle) in [(Leg::Left, [0.05, 0.1]), (Leg::Right, [-0.02, -0.1])] {
            let [x0, x1, y0, y1] = g.sole.bounds(leg);
            for (dx, dy) in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)] {
                corners.push([ankle[0] + dx, ankle[1] + dy]);
            }
        }
        let ours = hull(corners.clone());
        let theirs = ConvexPolygon::hull(&corners).unwrap();
        let mut seed = 12345u64;
        for _ in 0..2000 {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = ((seed >> 11) as f64 / (1u64 << 53) as f64) * 0.6 - 0.3;
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let y = ((seed >> 11) as f64 / (1u64 << 53) as f64) * 0.6 - 0.3;
            let a = signed_distance(&ours, [x, y]);
            let b = theirs.signed_distance([x, y]);
            assert!((a - b).abs() < 1e-12, "({x}, {y}): {a} vs {b}");
        }
    }

    #[test]
    fn a_turned_foot_turns_its_support_polygon() {
        // The left foot alone, turned a quarter turn: its toe points along +y, so a CoP at the
        // toe's distance along +y sits on the boundary, and the same distance along +x (beyond
        // the sole's half-width) lies outside by the difference.
        let g = keel_robot::RobotConfig::reference().geometry;
        let mut t = PlantTruth::default();
        t.feet[0].in_contact = 1;
        t.feet[0].yaw_rad = std::f64::consts::FRAC_PI_2;
        t.cop_m = [0.0, g.sole.front_m];
        assert!(cop_margin(&t, &g).abs() < 1e-12, "{}", cop_margin(&t, &g));
        t.cop_m = [g.sole.front_m, 0.0];
        let outside = g.sole.inner_m - g.sole.front_m; // +x of the turned foot is its inner side
        assert!(g.sole.front_m > g.sole.inner_m);
        assert!(
            (cop_margin(&t, &g) - outside).abs() < 1e-12,
            "{}",
            cop_margin(&t, &g)
        );
    }
}
