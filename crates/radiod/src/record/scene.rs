//! The scene pictures, pure: the geofence as a box and the computation network's edges as
//! lines coloured by their delivery rate, both as `foxglove.SceneUpdate`s in the Foxglove
//! SDK's own message type, encoding and schema record (the recorder writes them, the live view
//! sends the same bytes). No IO, no clock: the caller passes the time in.

use std::collections::BTreeMap;

use foxglove::messages::{
    line_primitive, Color, CubePrimitive, Duration as FgDuration, KeyValuePair, LinePrimitive,
    Point3, Pose, Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3,
};

use crate::network::EdgeReport;
use crate::record::encode::WORLD_FRAME;
use crate::record::event::WallTime;

/// How often the daemon records the geofence and the network (`daemon::recording`), and so
/// how often a viewer gets them.
pub const SCENE_PERIOD: std::time::Duration = std::time::Duration::from_secs(1);

/// How long a scene entity stays without a newer one. Both are recorded every
/// [`SCENE_PERIOD`], so an edge that is deleted (or a geofence a viewer stops getting)
/// vanishes within this, and a viewer that connects sees both within one period.
pub const ENTITY_LIFETIME: std::time::Duration = std::time::Duration::from_secs(3);

/// `scene`'s protobuf bytes, by the SDK's own encoder. `None` only if that encoder refused a
/// growable buffer, which it cannot.
pub fn encode_scene(scene: &SceneUpdate) -> Option<Vec<u8>> {
    use foxglove::Encode as _;
    let mut buf = Vec::with_capacity(scene.encoded_len().unwrap_or(0));
    scene.encode(&mut buf).ok()?;
    Some(buf)
}

/// The schema record of `foxglove.SceneUpdate` as the SDK advertises it: a FileDescriptorSet
/// of its defining file and imports.
pub fn scene_update_descriptor_set() -> Option<Vec<u8>> {
    use foxglove::Encode as _;
    SceneUpdate::get_schema().map(|s| s.data.into_owned())
}

/// The SDK's timestamp of `at`. Seconds past 2106 (u32) saturate.
pub fn timestamp(at: WallTime) -> Timestamp {
    Timestamp::new(
        u32::try_from(at.unix_secs()).unwrap_or(u32::MAX),
        at.subsec_ns(),
    )
}

fn lifetime() -> Option<FgDuration> {
    // A few seconds: fits.
    Some(FgDuration::new(
        i32::try_from(ENTITY_LIFETIME.as_secs()).unwrap_or(i32::MAX),
        ENTITY_LIFETIME.subsec_nanos(),
    ))
}

/// World frame (z up, the config's) to the frame poses are recorded in: NED, `(x, −y, −z)`,
/// under the frame id [`WORLD_FRAME`] (the recorder's convention, kept so a layout fits both).
fn world_to_pose_frame(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], -p[2]]
}

/// The geofence `[min_m, max_m]` (world frame, z up) as one translucent box.
pub fn geofence(at: WallTime, min_m: [f64; 3], max_m: [f64; 3]) -> SceneUpdate {
    let ([x0, y0, z0], [x1, y1, z1]) = (min_m, max_m);
    let [x, y, z] = world_to_pose_frame([(x0 + x1) / 2.0, (y0 + y1) / 2.0, (z0 + z1) / 2.0]);
    let size = [(x1 - x0).abs(), (y1 - y0).abs(), (z1 - z0).abs()];
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(at)),
            frame_id: WORLD_FRAME.to_owned(),
            id: "geofence".to_owned(),
            lifetime: lifetime(),
            frame_locked: false,
            metadata: vec![
                KeyValuePair {
                    key: "min_m".to_owned(),
                    value: format!("{min_m:?}"),
                },
                KeyValuePair {
                    key: "max_m".to_owned(),
                    value: format!("{max_m:?}"),
                },
            ],
            cubes: vec![CubePrimitive {
                pose: Some(Pose {
                    position: Some(Vector3 { x, y, z }),
                    orientation: Some(Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    }),
                }),
                size: Some(Vector3 {
                    x: size[0],
                    y: size[1],
                    z: size[2],
                }),
                color: Some(Color {
                    r: 0.2,
                    g: 0.5,
                    b: 1.0,
                    a: 0.12,
                }),
            }],
            ..SceneEntity::default()
        }],
    }
}

/// One edge's traffic over the last window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeRate {
    pub src: u8,
    pub dst: u8,
    /// Copies offered in the window.
    pub offered: u64,
    /// Copies delivered in the window (duplicates included).
    pub delivered: u64,
}

impl EdgeRate {
    /// Delivered per offered, at most 1 (duplicates would push it over); `None` when nothing
    /// was offered in the window.
    pub fn delivery_rate(&self) -> Option<f64> {
        // Counts in one window stay far below 2^53: the conversion is exact.
        #[allow(clippy::cast_precision_loss)]
        (self.offered > 0).then(|| (self.delivered as f64 / self.offered as f64).min(1.0))
    }
}

/// The change of each current edge's counters since the last snapshot. `previous` holds
/// `(offered, delivered)` per edge and is replaced by this snapshot's; a counter that went
/// down (the statistics were reset) counts from zero.
pub fn edge_rates(
    edges: &[(u8, u8)],
    reports: &[EdgeReport],
    previous: &mut BTreeMap<(u8, u8), (u64, u64)>,
) -> Vec<EdgeRate> {
    let now: BTreeMap<(u8, u8), (u64, u64)> = reports
        .iter()
        .map(|r| ((r.src, r.dst), (r.offered, r.delivered)))
        .collect();
    let out = edges
        .iter()
        .map(|&(src, dst)| {
            let (o, d) = now.get(&(src, dst)).copied().unwrap_or((0, 0));
            let (po, pd) = previous.get(&(src, dst)).copied().unwrap_or((0, 0));
            let (offered, delivered) = if o < po || d < pd {
                (o, d)
            } else {
                (o - po, d - pd)
            };
            EdgeRate {
                src,
                dst,
                offered,
                delivered,
            }
        })
        .collect();
    *previous = now;
    out
}

/// Red at 0, yellow at 0.5, green at 1; grey for an edge that carried nothing.
pub fn rate_colour(rate: Option<f64>) -> Color {
    match rate {
        None => Color {
            r: 0.5,
            g: 0.5,
            b: 0.5,
            a: 0.6,
        },
        Some(r) => {
            let r = if r.is_finite() {
                r.clamp(0.0, 1.0)
            } else {
                0.0
            };
            Color {
                r: (2.0 * (1.0 - r)).min(1.0),
                g: (2.0 * r).min(1.0),
                b: 0.0,
                a: 1.0,
            }
        }
    }
}

/// Every edge whose two ends have a position (`positions`: agent → its latest pose, in the
/// pose frame) as a line from sender to receiver, coloured by [`rate_colour`], its rate and
/// counts in the entity's metadata.
pub fn network(
    at: WallTime,
    rates: &[EdgeRate],
    positions: &BTreeMap<u8, [f64; 3]>,
) -> SceneUpdate {
    let entities = rates
        .iter()
        .filter_map(|e| {
            let a = positions.get(&e.src)?;
            let b = positions.get(&e.dst)?;
            let rate = e.delivery_rate();
            let point = |p: &[f64; 3]| Point3 {
                x: p[0],
                y: p[1],
                z: p[2],
            };
            Some(SceneEntity {
                timestamp: Some(timestamp(at)),
                frame_id: WORLD_FRAME.to_owned(),
                id: format!("edge/{}-{}", e.src, e.dst),
                lifetime: lifetime(),
                frame_locked: false,
                metadata: vec![
                    KeyValuePair {
                        key: "delivery_rate".to_owned(),
                        value: rate.map_or_else(|| "idle".to_owned(), |r| format!("{r:.3}")),
                    },
                    KeyValuePair {
                        key: "offered".to_owned(),
                        value: e.offered.to_string(),
                    },
                    KeyValuePair {
                        key: "delivered".to_owned(),
                        value: e.delivered.to_string(),
                    },
                ],
                lines: vec![LinePrimitive {
                    r#type: line_primitive::Type::LineList.into(),
                    pose: None,
                    thickness: 0.02,
                    scale_invariant: false,
                    points: vec![point(a), point(b)],
                    color: Some(rate_colour(rate)),
                    colors: Vec::new(),
                    indices: Vec::new(),
                }],
                ..SceneEntity::default()
            })
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(src: u8, dst: u8, offered: u64, delivered: u64) -> EdgeReport {
        EdgeReport {
            src,
            dst,
            offered,
            delivered,
            ..EdgeReport::default()
        }
    }

    #[test]
    fn the_geofence_box_sits_in_the_pose_frame() {
        let s = geofence(
            WallTime::from_unix_ns(5),
            [-2.0, -1.0, 0.0],
            [2.0, 3.0, 2.5],
        );
        let e = &s.entities[0];
        assert_eq!(e.frame_id, "world");
        let c = &e.cubes[0];
        let p = c.pose.as_ref().unwrap().position.as_ref().unwrap();
        // Centre (0, 1, 1.25) z up is (0, -1, -1.25) NED, as the recorded poses are.
        assert_eq!((p.x, p.y, p.z), (0.0, -1.0, -1.25));
        let size = c.size.as_ref().unwrap();
        assert_eq!((size.x, size.y, size.z), (4.0, 4.0, 2.5));
    }

    #[test]
    fn rates_are_per_window_and_survive_a_reset() {
        let edges = [(1, 2), (2, 1), (3, 1)];
        let mut prev = BTreeMap::new();
        let r = edge_rates(
            &edges,
            &[report(1, 2, 100, 90), report(2, 1, 10, 10)],
            &mut prev,
        );
        assert_eq!(r[0].delivery_rate(), Some(0.9));
        assert_eq!(r[1].delivery_rate(), Some(1.0));
        // An edge with no report carried nothing.
        assert_eq!(r[2].delivery_rate(), None);
        let r = edge_rates(
            &edges,
            &[report(1, 2, 200, 140), report(2, 1, 12, 11)],
            &mut prev,
        );
        assert_eq!((r[0].offered, r[0].delivered), (100, 50));
        assert_eq!(r[0].delivery_rate(), Some(0.5));
        // Reset: the counters went down, so this snapshot is the window.
        let r = edge_rates(&edges, &[report(1, 2, 4, 1)], &mut prev);
        assert_eq!((r[0].offered, r[0].delivered), (4, 1));
        assert_eq!(r[1].delivery_rate(), None);
    }

    #[test]
    fn duplicates_never_make_a_rate_over_one() {
        let e = EdgeRate {
            src: 1,
            dst: 2,
            offered: 10,
            delivered: 13,
        };
        assert_eq!(e.delivery_rate(), Some(1.0));
    }

    #[test]
    fn colour_runs_red_to_green_and_idle_is_grey() {
        let red = rate_colour(Some(0.0));
        assert_eq!((red.r, red.g), (1.0, 0.0));
        let green = rate_colour(Some(1.0));
        assert_eq!((green.r, green.g), (0.0, 1.0));
        let half = rate_colour(Some(0.5));
        assert_eq!((half.r, half.g), (1.0, 1.0));
        let idle = rate_colour(None);
        assert_eq!((idle.r, idle.g, idle.b), (0.5, 0.5, 0.5));
        assert_eq!(rate_colour(Some(f64::NAN)).r, 1.0);
    }

    #[test]
    fn an_edge_is_drawn_only_between_two_known_positions() {
        let rates = [
            EdgeRate {
                src: 1,
                dst: 2,
                offered: 4,
                delivered: 1,
            },
            EdgeRate {
                src: 2,
                dst: 3,
                offered: 4,
                delivered: 4,
            },
        ];
        let positions = BTreeMap::from([(1, [0.0, 0.0, -1.0]), (2, [1.0, 0.0, -1.0])]);
        let s = network(WallTime::default(), &rates, &positions);
        assert_eq!(s.entities.len(), 1);
        let e = &s.entities[0];
        assert_eq!(e.id, "edge/1-2");
        let line = &e.lines[0];
        assert_eq!(line.points.len(), 2);
        assert_eq!((line.points[1].x, line.points[1].z), (1.0, -1.0));
        assert_eq!(line.color.as_ref().unwrap(), &rate_colour(Some(0.25)));
        assert!(e
            .metadata
            .iter()
            .any(|kv| kv.key == "delivery_rate" && kv.value == "0.250"));
    }
}
