//! The fixed world: ITTF table, net and floor, in the paper's coordinates
//! (origin at the table centre on the playing surface, x across, y along,
//! z up; the robot's half is y < 0).

use glam::DVec3;

/// Half of the 1.525 m table width (x).
pub const TABLE_HALF_WIDTH: f64 = 0.7625;
/// Half of the 2.74 m table length (y).
pub const TABLE_HALF_LENGTH: f64 = 1.37;
/// Thickness of the table top, used for robot-table collision.
pub const TABLE_THICKNESS: f64 = 0.03;
/// Height of the net top above the playing surface (15.25 cm).
pub const NET_HEIGHT: f64 = 0.1525;
/// Half the net's length: the posts stand 15.25 cm outside each side line.
pub const NET_HALF_WIDTH: f64 = TABLE_HALF_WIDTH + 0.1525;
/// Half the net's thickness (a 4 mm net).
pub const NET_HALF_THICKNESS: f64 = 0.002;
/// Floor height (the playing surface is 0.76 m above it).
pub const FLOOR_Z: f64 = -0.76;

/// Whether a point's (x, y) lies over the table top.
pub fn over_table(point: DVec3) -> bool {
    point.x.abs() <= TABLE_HALF_WIDTH && point.y.abs() <= TABLE_HALF_LENGTH
}

/// Distance from a point to the opponent's half of the playing surface
/// (the rectangle |x| <= half width, 0 <= y <= half length, z = 0).
pub fn distance_to_opponent_surface(point: DVec3) -> f64 {
    let dx = (point.x.abs() - TABLE_HALF_WIDTH).max(0.0);
    let dy = if point.y < 0.0 {
        -point.y
    } else {
        (point.y - TABLE_HALF_LENGTH).max(0.0)
    };
    (dx * dx + dy * dy + point.z * point.z).sqrt()
}

/// Distance from a point to the table-top box (zero inside).
pub fn distance_to_table_box(point: DVec3) -> f64 {
    let dx = (point.x.abs() - TABLE_HALF_WIDTH).max(0.0);
    let dy = (point.y.abs() - TABLE_HALF_LENGTH).max(0.0);
    let dz = (point.z - 0.0).max(-TABLE_THICKNESS - point.z).max(0.0);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opponent_surface_distance_is_height_above_it_and_grows_off_it() {
        assert_eq!(distance_to_opponent_surface(DVec3::new(0.3, 0.5, 0.2)), 0.2);
        let beside = distance_to_opponent_surface(DVec3::new(1.7625, 0.5, 0.0));
        assert!((beside - 1.0).abs() < 1e-12);
        let robot_side = distance_to_opponent_surface(DVec3::new(0.0, -0.3, 0.4));
        assert!((robot_side - 0.5).abs() < 1e-12);
    }

    #[test]
    fn table_box_distance_is_zero_inside_and_euclidean_outside() {
        assert_eq!(distance_to_table_box(DVec3::new(0.1, 0.1, -0.01)), 0.0);
        let above = distance_to_table_box(DVec3::new(0.1, -1.0, 0.3));
        assert!((above - 0.3).abs() < 1e-12);
        let below = distance_to_table_box(DVec3::new(0.0, 0.0, -0.13));
        assert!((below - 0.1).abs() < 1e-12);
    }
}
