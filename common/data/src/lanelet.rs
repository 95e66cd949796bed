//! An intersection's lanelet2 map as lines to draw: the live view puts the forecasts on
//! the road they are made on, not on an empty canvas.
//!
//! SinD ships one lanelet2 file per site (`maps/<site>_lanelet2.osm`, JOSM's OSM XML).
//! Its nodes carry *local* latitude and longitude around (0, 0); SinD's ground frame is
//! those angles times the earth's radius, 6 378 137 m per radian (x east from the
//! longitude, y north from the latitude) — the convention `kigan-synth`'s layout was
//! measured with, which puts the map's named lane-boundary nodes on the crosswalk
//! edges. Only ways are read (lane boundaries, curbs, stop lines, zebra markings, each
//! with its `type` tag); lanelet relations add no line of their own.
//!
//! A file that is not such a map is an error naming the file and, where the XML has
//! one, its line; a way that names a node the file lacks is one too (nothing drawn
//! from a broken map).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

/// Metres per radian of SinD's local latitude/longitude.
pub const EARTH_RADIUS_M: f64 = 6_378_137.0;

/// One way of the map: its `type` tag (`line_thin`, `curbstone`, `stop_line`,
/// `zebra_marking`, `virtual`, …; empty when it has none) and its points (metres, SinD's
/// ground frame).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapLine {
    pub kind: String,
    pub points: Vec<[f32; 2]>,
}

/// The lines of a lanelet2 map.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct LaneletMap {
    pub lines: Vec<MapLine>,
}

/// Why a lanelet2 map could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LaneletError {
    #[error("{}: cannot read the map", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not XML", path.display())]
    Xml {
        path: PathBuf,
        #[source]
        source: roxmltree::Error,
    },
    #[error("{}: the root element is <{root}>, not <osm>", path.display())]
    NotOsm { path: PathBuf, root: String },
    #[error("{}:{line}: {what}", path.display())]
    Bad {
        path: PathBuf,
        line: u32,
        what: String,
    },
}

impl LaneletMap {
    /// Reads the map at `path`.
    pub fn read(path: &Path) -> Result<LaneletMap, LaneletError> {
        let text = std::fs::read_to_string(path).map_err(|source| LaneletError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        LaneletMap::parse(path, &text)
    }

    /// Parses the text of a map (`path` names it in errors).
    pub fn parse(path: &Path, text: &str) -> Result<LaneletMap, LaneletError> {
        let doc = roxmltree::Document::parse(text).map_err(|source| LaneletError::Xml {
            path: path.to_path_buf(),
            source,
        })?;
        let root = doc.root_element();
        if root.tag_name().name() != "osm" {
            return Err(LaneletError::NotOsm {
                path: path.to_path_buf(),
                root: root.tag_name().name().to_string(),
            });
        }
        let bad = |n: roxmltree::Node, what: String| LaneletError::Bad {
            path: path.to_path_buf(),
            line: doc.text_pos_at(n.range().start).row,
            what,
        };
        let attr = |n: roxmltree::Node, name: &str| -> Result<String, LaneletError> {
            n.attribute(name).map(str::to_string).ok_or_else(|| {
                bad(
                    n,
                    format!("<{}> has no {name} attribute", n.tag_name().name()),
                )
            })
        };
        let number = |n: roxmltree::Node, name: &str| -> Result<f64, LaneletError> {
            let v = attr(n, name)?;
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(n, format!("{name}='{v}' is not a number")))
        };
        let mut nodes: HashMap<String, [f32; 2]> = HashMap::new();
        for n in root.children().filter(|n| n.has_tag_name("node")) {
            let id = attr(n, "id")?;
            let lat = number(n, "lat")?;
            let lon = number(n, "lon")?;
            let xy = [
                (lon.to_radians() * EARTH_RADIUS_M) as f32,
                (lat.to_radians() * EARTH_RADIUS_M) as f32,
            ];
            nodes.insert(id, xy);
        }
        let mut lines = Vec::new();
        for w in root.children().filter(|n| n.has_tag_name("way")) {
            let mut points = Vec::new();
            let mut kind = String::new();
            for c in w.children().filter(|c| c.is_element()) {
                if c.has_tag_name("nd") {
                    let r = attr(c, "ref")?;
                    let p = nodes.get(&r).ok_or_else(|| {
                        bad(c, format!("the way names node {r}, which the map lacks"))
                    })?;
                    points.push(*p);
                } else if c.has_tag_name("tag") && c.attribute("k") == Some("type") {
                    kind = attr(c, "v")?;
                }
            }
            if points.len() >= 2 {
                lines.push(MapLine { kind, points });
            }
        }
        Ok(LaneletMap { lines })
    }

    /// `[min x, min y, max x, max y]` of every point, if there is one.
    pub fn extent(&self) -> Option<[f32; 4]> {
        let mut points = self.lines.iter().flat_map(|l| &l.points);
        let first = points.next()?;
        Some(
            points.fold([first[0], first[1], first[0], first[1]], |e, p| {
                [
                    e[0].min(p[0]),
                    e[1].min(p[1]),
                    e[2].max(p[0]),
                    e[3].max(p[1]),
                ]
            }),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MAP: &str = "<?xml version='1.0' encoding='UTF-8'?>
<osm version='0.6' generator='JOSM'>
  <node id='-1' lat='0' lon='0' />
  <node id='-2' lat='0' lon='0.0001' />
  <node id='-3' lat='0.0002' lon='0.0001'>
    <tag k='name' v='N_0' />
  </node>
  <way id='-10'>
    <nd ref='-1' />
    <nd ref='-2' />
    <nd ref='-3' />
    <tag k='type' v='curbstone' />
  </way>
  <way id='-11'>
    <nd ref='-3' />
  </way>
  <relation id='-20'>
    <member type='way' ref='-10' role='left' />
    <tag k='type' v='lanelet' />
  </relation>
</osm>
";

    #[test]
    fn ways_become_lines_in_metres() {
        let m = LaneletMap::parse(Path::new("m.osm"), MAP).unwrap();
        // 0.0001° = 1.745329e-6 rad → 11.1319 m; 0.0002° → 22.2639 m.
        assert_eq!(m.lines.len(), 1, "a one-node way draws nothing");
        let l = &m.lines[0];
        assert_eq!(l.kind, "curbstone");
        assert_eq!(l.points.len(), 3);
        assert_eq!(l.points[0], [0.0, 0.0]);
        assert!((l.points[1][0] - 11.1319).abs() < 1e-3, "{:?}", l.points);
        assert_eq!(l.points[1][1], 0.0);
        assert!((l.points[2][1] - 22.2639).abs() < 1e-3, "{:?}", l.points);
        let e = m.extent().unwrap();
        assert_eq!(e[..2], [0.0, 0.0]);
        assert!((e[2] - 11.1319).abs() < 1e-3 && (e[3] - 22.2639).abs() < 1e-3);
    }

    #[test]
    fn a_broken_map_names_its_file_and_line() {
        let missing = MAP.replace("<nd ref='-2' />", "<nd ref='-7' />");
        let e = LaneletMap::parse(Path::new("m.osm"), &missing).unwrap_err();
        assert_eq!(
            e.to_string(),
            "m.osm:10: the way names node -7, which the map lacks"
        );
        let nan = MAP.replace("lon='0.0001' />", "lon='east' />");
        let e = LaneletMap::parse(Path::new("m.osm"), &nan).unwrap_err();
        assert_eq!(e.to_string(), "m.osm:4: lon='east' is not a number");
        let e = LaneletMap::parse(Path::new("m.osm"), "<svg/>").unwrap_err();
        assert!(e.to_string().contains("<svg>, not <osm>"), "{e}");
        let e = LaneletMap::parse(Path::new("m.osm"), "<osm>").unwrap_err();
        assert!(e.to_string().starts_with("m.osm: not XML"), "{e}");
        assert!(LaneletMap::read(Path::new("/nonexistent/m.osm")).is_err());
        assert_eq!(LaneletMap::default().extent(), None);
    }
}
