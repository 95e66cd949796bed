//! The readers on every real file under `../shared/data`: row and track counts asserted
//! against the files (counted independently here from the raw text), the Tianjin phase
//! timeline, and the window assembler against a brute-force count on real recordings.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use kigan_data::AgentClass;
use kigan_data::dataset::Dataset;
use kigan_data::ethucy::{self, EthFile};
use kigan_data::lanelet::LaneletMap;
use kigan_data::signal::{PhaseTimeline, SiteLights, phase};
use kigan_data::sind::{self, Recording, Violation};
use kigan_data::window::{Assembler, WindowConfig};
use kigan_tests::data_or_skip;

/// Data lines of a CSV file (non-empty lines after the header), counted as text.
fn csv_data_lines(p: &Path) -> usize {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .count()
}

/// Distinct values of the first CSV column, counted as text.
fn csv_distinct_first(p: &Path) -> usize {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .filter(|s| !s.is_empty())
        .collect::<BTreeSet<_>>()
        .len()
}

#[test]
fn sind_pedestrian_recordings_parse_with_exact_counts() {
    let Some(root) = data_or_skip("sind_pedestrian_recordings_parse_with_exact_counts") else {
        return;
    };
    for (dir, tracks, rows) in [
        ("chongqing_6_22_NR_1", 40, 15_453),
        ("changchun_pudong_507_009", 49, 10_451),
    ] {
        let d = root.join("sind").join(dir);
        let rec = Recording::load(&d).unwrap();
        let file = rec.files.ped_tracks.clone().unwrap();
        assert_eq!(rec.pedestrians.len(), rows, "{dir}");
        assert_eq!(rec.pedestrians.len(), csv_data_lines(&file), "{dir}");
        assert_eq!(rec.track_count(), tracks, "{dir}");
        assert_eq!(rec.track_count(), csv_distinct_first(&file), "{dir}");
        assert!(
            rec.pedestrians
                .iter()
                .all(|r| r.agent_type == AgentClass::Pedestrian)
        );
        let lights = rec.lights.as_ref().expect("light timeline");
        assert_eq!(lights.changes.len(), csv_data_lines(&lights.path));
        assert!(lights.columns.len() >= 2);
    }
}

/// The Tianjin map: every way of two or more nodes becomes a line (counted from the raw
/// text), and the lines span the field of view `kigan-synth`'s layout measured off it.
#[test]
fn the_tianjin_lanelet_map_reads_into_lines_over_the_field_of_view() {
    let Some(root) =
        data_or_skip("the_tianjin_lanelet_map_reads_into_lines_over_the_field_of_view")
    else {
        return;
    };
    let path = root.join("sind").join("maps").join("tianjin_lanelet2.osm");
    let map = LaneletMap::read(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    let ways = text.matches("<way ").count();
    assert_eq!(map.lines.len(), ways, "every way has nodes");
    assert_eq!(
        map.lines.iter().filter(|l| l.kind == "stop_line").count(),
        text.matches("v='stop_line'").count()
    );
    let e = map.extent().unwrap();
    // layout.rs: the mapped area is x -26.4..58.0, y -10.1..44.0 (rounded to 0.1 m).
    for (got, want) in e.iter().zip([-26.4, -10.1, 58.0, 44.0]) {
        assert!((got - want).abs() < 0.06, "extent {e:?}");
    }
}

#[test]
fn tianjin_metadata_parses_with_exact_counts() {
    let Some(root) = data_or_skip("tianjin_metadata_parses_with_exact_counts") else {
        return;
    };
    let d = root.join("sind").join("tianjin_8_2_1");
    let rec = Recording::load(&d).unwrap();
    assert_eq!(rec.veh_meta.len(), 611);
    assert_eq!(
        rec.veh_meta.len(),
        csv_data_lines(rec.files.veh_meta.as_ref().unwrap())
    );
    let mut by: HashMap<AgentClass, usize> = HashMap::new();
    let mut inconsistent = Vec::new();
    for m in &rec.veh_meta {
        *by.entry(m.class).or_default() += 1;
        if m.frame_nums != m.final_frame - m.initial_frame + 1 {
            inconsistent.push(m.track_id.as_str());
        }
        // The real file puts width before length: lengths must be the larger.
        assert!(
            m.length >= m.width,
            "track {}: length {} width {}",
            m.track_id,
            m.length,
            m.width
        );
    }
    // A quirk of the real file: track 359 says Frame_nums 104 for frames 6905..=6971.
    assert_eq!(inconsistent, vec!["359"]);
    let want = [
        (AgentClass::Car, 268),
        (AgentClass::Motorcycle, 171),
        (AgentClass::Bicycle, 131),
        (AgentClass::Tricycle, 33),
        (AgentClass::Bus, 4),
        (AgentClass::Truck, 4),
    ];
    for (c, n) in want {
        assert_eq!(by.get(&c).copied().unwrap_or(0), n, "{c}");
    }
    assert_eq!(
        rec.veh_meta
            .iter()
            .filter(|m| m.violation == Violation::RedLightRunning)
            .count(),
        101
    );
    assert_eq!(
        rec.veh_meta
            .iter()
            .filter(|m| m.violation == Violation::YellowLightRunning)
            .count(),
        15
    );
    assert_eq!(rec.ped_meta.len(), 66);
    assert_eq!(
        rec.ped_meta.len(),
        csv_data_lines(rec.files.ped_meta.as_ref().unwrap())
    );
    let meta = rec.meta.as_ref().unwrap();
    assert_eq!(meta.city, "Tianjin");
    assert!((meta.duration_s - 1201.6).abs() < 1e-9);
    assert_eq!(meta.tps_num, 677);
    let total: u32 = meta.class_counts.iter().map(|(_, n)| n).sum();
    assert_eq!(total, 677);
    assert!(meta.class_counts.contains(&(AgentClass::Pedestrian, 66)));
}

#[test]
fn tianjin_phase_timeline() {
    let Some(root) = data_or_skip("tianjin_phase_timeline") else {
        return;
    };
    let rec = Recording::load(&root.join("sind").join("tianjin_8_2_1")).unwrap();
    let lights = rec.lights.as_ref().unwrap();
    assert_eq!(lights.columns.len(), 8);
    let p = PhaseTimeline::from_lights(lights, &SiteLights::tianjin(), rec.frame_end()).unwrap();
    assert!(p.issues.is_empty(), "{:?}", p.issues);
    assert_eq!(p.codes[96], phase::NS_GREEN);
    assert_eq!(
        p.codes[97],
        phase::NS_YELLOW,
        "RawFrameID 290 → data frame 97 switches 1 → 2"
    );
    assert_eq!(p.codes[126], phase::NS_YELLOW);
    assert_eq!(p.codes[127], phase::ALL_RED);
    assert_eq!(p.codes[136], phase::ALL_RED);
    assert_eq!(p.codes[137], phase::EW_GREEN);
    // The cycle: NS green starts about 60 s apart.
    let starts = p.ns_green_starts();
    assert!(starts.len() >= 15, "{starts:?}");
    let gaps: Vec<f64> = starts
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 * 0.1001)
        .collect();
    let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
    assert!(
        (mean - 60.0).abs() < 2.0,
        "mean cycle {mean} s, gaps {gaps:?}"
    );
    // Every frame of the recording has a known code.
    assert!(p.codes.iter().all(|&c| c != phase::UNKNOWN));
    let share = p.share();
    assert!((share.iter().sum::<f64>() - 1.0).abs() < 1e-9);
}

#[test]
fn other_sites_phase_timelines_are_consistent() {
    let Some(root) = data_or_skip("other_sites_phase_timelines_are_consistent") else {
        return;
    };
    for dir in ["chongqing_6_22_NR_1", "changchun_pudong_507_009"] {
        let rec = Recording::load(&root.join("sind").join(dir)).unwrap();
        let site = SiteLights::for_recording(&rec.name);
        let p = PhaseTimeline::from_lights(rec.lights.as_ref().unwrap(), &site, rec.frame_end())
            .unwrap();
        let share = p.share();
        assert!(share[phase::NS_GREEN as usize] > 0.1, "{dir}: {share:?}");
        assert!(share[phase::EW_GREEN as usize] > 0.1, "{dir}: {share:?}");
        // Both files' timestamps run on another clock than RawFrameID: reported once.
        assert_eq!(p.issues.len(), 1, "{dir}: {:?}", p.issues);
        assert!(
            p.issues[0].message.contains("clocks disagree"),
            "{dir}: {:?}",
            p.issues
        );
    }
}

#[test]
fn every_eth_ucy_file_parses_with_exact_counts() {
    let Some(root) = data_or_skip("every_eth_ucy_file_parses_with_exact_counts") else {
        return;
    };
    let mut n = 0;
    for split in ["train", "val"] {
        let mut files: Vec<_> = std::fs::read_dir(root.join("eth_ucy").join(split))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        for p in files {
            let f = EthFile::read(&p).unwrap();
            let text = std::fs::read_to_string(&p).unwrap();
            let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
            assert_eq!(f.rows.len(), lines.len(), "{}", p.display());
            let ids: BTreeSet<&str> = lines
                .iter()
                .map(|l| l.split_whitespace().nth(1).unwrap())
                .collect();
            assert_eq!(f.track_count(), ids.len(), "{}", p.display());
            n += 1;
        }
    }
    assert_eq!(n, 16);
    let f = EthFile::read(&root.join("eth_ucy/train/students001_train.txt")).unwrap();
    assert_eq!((f.rows.len(), f.track_count()), (18_353, 375));
    let f = EthFile::read(&root.join("eth_ucy/val/crowds_zara01_val.txt")).unwrap();
    assert_eq!((f.rows.len(), f.track_count()), (846, 29));
}

#[test]
fn eth_ucy_leave_one_out() {
    let Some(root) = data_or_skip("eth_ucy_leave_one_out") else {
        return;
    };
    let root = root.join("eth_ucy");
    for scene in ethucy::SCENES {
        let s = ethucy::loo_split(&root, scene).unwrap();
        let names = |v: &[std::path::PathBuf]| {
            v.iter()
                .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
                .collect::<Vec<_>>()
        };
        for n in names(&s.train).iter().chain(names(&s.val).iter()) {
            assert_ne!(
                ethucy::scene_of(n),
                Some(scene),
                "{scene}: {n} leaks into training"
            );
        }
        assert!(
            names(&s.test)
                .iter()
                .all(|n| ethucy::scene_of(n) == Some(scene))
        );
        assert!(
            s.train
                .iter()
                .all(|p| p.parent().unwrap().ends_with("train"))
        );
        assert!(s.val.iter().all(|p| p.parent().unwrap().ends_with("val")));
    }
    let univ = ethucy::loo_split(&root, "univ").unwrap();
    assert_eq!(univ.test.len(), 2);
    assert_eq!(univ.train.len(), 6);
    assert!(ethucy::loo_split(&root, "mars").is_err());
}

/// Brute-force: per track, anchors t where frames t-obs+1 ..= t+pred are all present.
fn brute_force_windows(rows: &[(String, u32)], obs: u32, pred: u32) -> (u64, u64) {
    let mut by: HashMap<&str, BTreeSet<u32>> = HashMap::new();
    for (id, f) in rows {
        by.entry(id.as_str()).or_default().insert(*f);
    }
    let mut anchors = BTreeSet::new();
    let mut agent_windows = 0;
    for frames in by.values() {
        for &t in frames {
            if t + 1 < obs {
                continue;
            }
            if (t + 1 - obs..=t + pred).all(|g| frames.contains(&g)) {
                agent_windows += 1;
                anchors.insert(t);
            }
        }
    }
    (anchors.len() as u64, agent_windows)
}

#[test]
fn window_counts_equal_brute_force_on_real_recordings() {
    let Some(root) = data_or_skip("window_counts_equal_brute_force_on_real_recordings") else {
        return;
    };
    for dir in ["chongqing_6_22_NR_1", "changchun_pudong_507_009"] {
        let d = root.join("sind").join(dir);
        // Independent path: raw CSV text → (track, frame) pairs.
        let file = sind::RecordingFiles::discover(&d)
            .unwrap()
            .ped_tracks
            .unwrap();
        let text = std::fs::read_to_string(&file).unwrap();
        let rows: Vec<(String, u32)> = text
            .lines()
            .skip(1)
            .map(|l| {
                let mut it = l.split(',');
                (
                    it.next().unwrap().to_string(),
                    it.next().unwrap().parse().unwrap(),
                )
            })
            .collect();
        let ds = Dataset::load(&d).unwrap();
        for (obs, pred) in [(12u32, 12u32), (12, 18), (8, 12)] {
            let cfg = WindowConfig {
                obs_len: obs as usize,
                pred_len: pred as usize,
                ..WindowConfig::default()
            };
            let (w, stats) = Assembler::run_all(cfg, &ds.frames).unwrap();
            let (scenes, agents) = brute_force_windows(&rows, obs, pred);
            assert!(
                agents > 1000,
                "{dir}: too few windows to be a real test ({agents})"
            );
            assert_eq!(stats.windows, scenes, "{dir} {obs}/{pred}");
            assert_eq!(stats.agent_windows, agents, "{dir} {obs}/{pred}");
            assert_eq!(w.iter().map(|w| w.agents.len() as u64).sum::<u64>(), agents);
            assert_eq!(stats.overflow_windows, 0);
        }
    }
}

#[test]
fn eth_ucy_windows_equal_brute_force() {
    let Some(root) = data_or_skip("eth_ucy_windows_equal_brute_force") else {
        return;
    };
    for name in [
        "eth_ucy/val/biwi_eth_val.txt",
        "eth_ucy/val/students001_val.txt",
    ] {
        let p = root.join(name);
        let f = EthFile::read(&p).unwrap();
        let rows: Vec<(String, u32)> = f
            .rows
            .iter()
            .map(|r| (r.id.to_string(), (r.raw_frame / 10) as u32))
            .collect();
        let ds = Dataset::load(&p).unwrap();
        let (_, stats) = Assembler::run_all(
            WindowConfig {
                obs_len: 8,
                pred_len: 12,
                ..WindowConfig::default()
            },
            &ds.frames,
        )
        .unwrap();
        let (scenes, agents) = brute_force_windows(&rows, 8, 12);
        assert!(agents > 50, "{name}: {agents}");
        assert_eq!(stats.agent_windows, agents, "{name}");
        assert_eq!(stats.windows, scenes, "{name}");
    }
}
