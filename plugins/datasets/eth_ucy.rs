//! `eth_ucy`: ETH/UCY pedestrians, leave-one-scene-out (SPEC §2).
//!
//! Files: `<root>/<scene>/{train,val,test}/*.txt`, one observation per line,
//! `frame ped_id x y` separated by any whitespace, no header. The held-out `scene`'s
//! folder holds the other scenes' files in `train`/`val` and its own in `test`, so the
//! test stream is a different place than training: the natural shift.
//!
//! Windowing (default `sgan`, the Social-GAN protocol): frames of a file are indexed by
//! their unique sorted frame ids (jumps in frame id count as one step); every run of
//! L + J consecutive indices (stride `stride`, default 1) is a window; a pedestrian
//! present in all L + J frames of a window is a sample; a window is kept only if at
//! least `min_peds` (default 2, SGAN's "more than one") pedestrians are complete in it.
//! The other complete pedestrians of the window are the sample's neighbours. `strict`
//! also drops windows whose frame ids are not evenly spaced (a jump in the recording).
//!
//! Stream order: files in name order, frames in order within a file (timestamp =
//! file offset + frame / frames-per-second, with 10 frame ids per step of `dt`).
//! Sample ids are positions in the split's stream plus split × 2^40.
use super::loader::{self, RawSample, Skips};
use super::Frame;
use cuqds_contract::{defaults, Dataset, Plugin, PluginError, PluginResult, Splits, D};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const SCENES: [&str; 5] = ["eth", "hotel", "univ", "zara1", "zara2"];
/// Frame ids per step: the ETH/UCY files step by 10 frame ids per 0.4 s.
const FRAME_STEP: f64 = 10.0;

pub const PLUGIN: Plugin<dyn Dataset> = Plugin {
    summary: "ETH/UCY pedestrians, leave-one-scene-out, Social-GAN windowing (8 obs / 12 future at 0.4 s)",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.require("root", !p.root.is_empty(), "the path of the raw/ directory", "\"\"");
        c.require(
            "scene",
            SCENES.contains(&p.scene.as_str()),
            &format!("one of {}", SCENES.join(", ")),
            &p.scene,
        );
        c.at_least("obs_len", p.obs_len, 2);
        c.at_least("pred_len", p.pred_len, 1);
        c.at_least("stride", p.stride, 1);
        c.at_least("min_peds", p.min_peds, 1);
        c.positive("dt", p.dt);
        c.finish()?;
        Ok(Box::new(EthUcy {
            root: ctx.resolve(&p.root),
            p,
        }))
    },
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Windowing {
    /// Social-GAN: unique sorted frame ids are consecutive steps.
    #[default]
    Sgan,
    /// As `sgan`, but windows spanning a jump in frame id are dropped.
    Strict,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// The `raw/` directory holding `<scene>/{train,val,test}/` (relative to the config).
    pub root: String,
    /// The held-out test scene: eth, hotel, univ, zara1 or zara2.
    pub scene: String,
    pub obs_len: usize,
    pub pred_len: usize,
    /// Seconds per step (10 frame ids).
    pub dt: f64,
    pub windowing: Windowing,
    /// Window start stride in frames (SGAN `skip`).
    pub stride: usize,
    /// Minimum number of complete pedestrians for a window to be kept.
    pub min_peds: usize,
    pub frame: Frame,
    /// Neighbour slots per sample (nearest kept; 0 = no neighbours).
    pub max_neighbours: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            root: String::new(),
            scene: "eth".into(),
            obs_len: 8,
            pred_len: 12,
            dt: 0.4,
            windowing: Windowing::Sgan,
            stride: 1,
            min_peds: 2,
            frame: Frame::Agent,
            max_neighbours: 16,
        }
    }
}

pub struct EthUcy {
    p: Params,
    root: PathBuf,
}

/// One parsed file: observations grouped by unique frame.
struct Parsed {
    /// Sorted unique frame ids.
    frames: Vec<i64>,
    /// Per frame index: (ped, x, y).
    by_frame: Vec<Vec<(i64, f64, f64)>>,
    /// Per pedestrian: sorted frame indices where present.
    tracks: HashMap<i64, Vec<usize>>,
}

fn integer_id(v: f64, file: &Path, line: usize, what: &str) -> PluginResult<i64> {
    if !v.is_finite() || v.fract() != 0.0 || v.abs() > 1e15 {
        return Err(PluginError::input(
            file.display(),
            Some(format!("line {line}")),
            format!("{what} must be an integer, got {v}"),
        ));
    }
    Ok(v as i64)
}

/// One observation: (frame, pedestrian, x, y).
type Row = (i64, i64, f64, f64);

/// Parse one file into its sorted unique frame ids and rows; errors name the file,
/// the line and the reason.
pub(crate) fn parse_file(path: &Path) -> PluginResult<(Vec<i64>, Vec<Row>)> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| PluginError::input(path.display(), None, format!("cannot read: {e}")))?;
    let mut rows = Vec::new();
    let mut seen: HashMap<(i64, i64), usize> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.is_empty() {
            continue;
        }
        if fields.len() != 4 {
            return Err(PluginError::input(
                path.display(),
                Some(format!("line {ln}")),
                format!(
                    "expected 4 fields `frame ped_id x y`, found {}",
                    fields.len()
                ),
            ));
        }
        let frame = integer_id(
            loader::number(fields[0], path, ln, "frame")?,
            path,
            ln,
            "frame",
        )?;
        let ped = integer_id(
            loader::number(fields[1], path, ln, "ped_id")?,
            path,
            ln,
            "ped_id",
        )?;
        let x = loader::coordinate(fields[2], path, ln, "x")?;
        let y = loader::coordinate(fields[3], path, ln, "y")?;
        if let Some(prev) = seen.insert((frame, ped), ln) {
            return Err(PluginError::input(
                path.display(),
                Some(format!("line {ln}")),
                format!("pedestrian {ped} appears twice in frame {frame} (also line {prev})"),
            ));
        }
        rows.push((frame, ped, x, y));
    }
    if rows.is_empty() {
        return Err(PluginError::input(
            path.display(),
            None,
            "the file has no observations",
        ));
    }
    let mut frames: Vec<i64> = rows.iter().map(|r| r.0).collect();
    frames.sort_unstable();
    frames.dedup();
    Ok((frames, rows))
}

fn group(frames: Vec<i64>, rows: Vec<Row>) -> Parsed {
    let mut by_frame = vec![Vec::new(); frames.len()];
    let mut tracks: HashMap<i64, Vec<usize>> = HashMap::new();
    for (f, ped, x, y) in rows {
        let k = frames.binary_search(&f).expect("frame id from this file");
        by_frame[k].push((ped, x, y));
        tracks.entry(ped).or_default().push(k);
    }
    for t in tracks.values_mut() {
        t.sort_unstable();
    }
    Parsed {
        frames,
        by_frame,
        tracks,
    }
}

/// Longest run of consecutive frame indices in a sorted list.
fn longest_run(t: &[usize]) -> usize {
    let (mut best, mut cur) = (0, 0);
    for (i, &k) in t.iter().enumerate() {
        cur = if i > 0 && k == t[i - 1] + 1 {
            cur + 1
        } else {
            1
        };
        best = best.max(cur);
    }
    best
}

impl EthUcy {
    /// Windows of one file → samples (world frame) and skip counts.
    fn windows(&self, path: &Path) -> PluginResult<(Vec<RawSample>, Skips, f64)> {
        let p = &self.p;
        let (frames, rows) = parse_file(path)?;
        let d = group(frames, rows);
        let seq = p.obs_len + p.pred_len;
        let scene = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let secs_per_frame = p.dt / FRAME_STEP;
        let mut skips = Skips::default();
        skips.add(
            format!(
                "pedestrian tracks shorter than {seq} frames ({})",
                p.windowing.label()
            ),
            d.tracks.values().filter(|t| longest_run(t) < seq).count(),
        );
        // Evenly spaced frame ids: the file's usual step (the smallest difference).
        let step = d.frames.windows(2).map(|w| w[1] - w[0]).min().unwrap_or(1);
        let mut out = Vec::new();
        let n = d.frames.len();
        let mut start = 0;
        while start + seq <= n {
            let fr = &d.frames[start..start + seq];
            if p.windowing == Windowing::Strict && fr.windows(2).any(|w| w[1] - w[0] != step) {
                skips.add("windows spanning a jump in frame id (strict windowing)", 1);
                start += p.stride;
                continue;
            }
            // Pedestrians of the first frame present in every frame of the window.
            let complete: Vec<i64> = d.by_frame[start]
                .iter()
                .map(|r| r.0)
                .filter(|ped| {
                    let t = &d.tracks[ped];
                    let i = t.partition_point(|&k| k < start);
                    i + seq - 1 < t.len() && t[i + seq - 1] == start + seq - 1
                })
                .collect();
            if complete.len() < p.min_peds {
                skips.add(
                    format!(
                        "windows with fewer than {} complete pedestrians",
                        p.min_peds
                    ),
                    1,
                );
                start += p.stride;
                continue;
            }
            let pts: Vec<Vec<f64>> = complete
                .iter()
                .map(|ped| {
                    let mut v = Vec::with_capacity(seq * D);
                    for k in start..start + seq {
                        let r = d.by_frame[k]
                            .iter()
                            .find(|r| r.0 == *ped)
                            .expect("complete pedestrian");
                        v.extend([r.1, r.2]);
                    }
                    v
                })
                .collect();
            let t_obs = d.frames[start + p.obs_len - 1] as f64 * secs_per_frame;
            for (a, agent) in pts.iter().enumerate() {
                let neighbours = pts
                    .iter()
                    .enumerate()
                    .filter(|(b, _)| *b != a)
                    .map(|(_, o)| o[..p.obs_len * D].to_vec())
                    .collect();
                out.push(RawSample {
                    id: 0,
                    scene: scene.clone(),
                    timestamp: t_obs,
                    points: agent.clone(),
                    neighbours,
                });
            }
            start += p.stride;
        }
        let span = (d.frames[n - 1] - d.frames[0]) as f64 * secs_per_frame + p.dt;
        // Later files start after this one ends: subtract this file's first frame.
        let first = d.frames[0] as f64 * secs_per_frame;
        for s in &mut out {
            s.timestamp -= first;
        }
        Ok((out, skips, span))
    }

    fn split(&self, name: &str, index: u64) -> PluginResult<(cuqds_contract::Trajectories, Skips)> {
        let p = &self.p;
        let dir = self.root.join(&p.scene).join(name);
        let files = loader::list_files(&dir, "txt", false)?;
        // Parallel across files; each worker holds one file's text at a time.
        let parts: Vec<(Vec<RawSample>, Skips, f64)> = files
            .par_iter()
            .map(|f| self.windows(f))
            .collect::<PluginResult<_>>()?;
        let mut skips = Skips::default();
        let mut samples = Vec::new();
        let mut offset = 0.0;
        for (mut s, sk, span) in parts {
            for x in &mut s {
                x.timestamp += offset;
            }
            offset += span;
            samples.extend(s);
            skips.merge(sk);
        }
        if samples.is_empty() {
            return Err(loader::empty_split(
                &dir,
                name,
                &format!(
                    "no window of {} frames with {} complete pedestrians",
                    p.obs_len + p.pred_len,
                    p.min_peds
                ),
            ));
        }
        let (mut t, dropped) = loader::assemble(
            samples,
            p.obs_len,
            p.pred_len,
            p.dt,
            p.frame,
            p.max_neighbours,
        );
        skips.add(
            format!(
                "neighbours beyond max_neighbours = {} (nearest kept)",
                p.max_neighbours
            ),
            dropped,
        );
        for (k, id) in t.ids.iter_mut().enumerate() {
            *id = (index << 40) | k as u64;
        }
        Ok((t, skips))
    }
}

impl Windowing {
    fn label(self) -> &'static str {
        match self {
            Windowing::Sgan => "sgan",
            Windowing::Strict => "strict",
        }
    }
}

impl Dataset for EthUcy {
    fn load(&self) -> PluginResult<Splits> {
        let p = &self.p;
        let (train, mut skips) = self.split("train", 0)?;
        let (val, s2) = self.split("val", 1)?;
        let (test, s3) = self.split("test", 2)?;
        skips.merge(s2);
        skips.merge(s3);
        let seq = p.obs_len + p.pred_len;
        let protocol = format!(
            "ETH/UCY leave-one-scene-out, test scene {}: {} windowing ({} consecutive {} frames, stride {}, pedestrian present in all, windows with >= {} pedestrians{}), L={} J={} dt={}s; {}/{}/{} samples",
            p.scene,
            match p.windowing {
                Windowing::Sgan => "Social-GAN",
                Windowing::Strict => "strict",
            },
            seq,
            match p.windowing {
                Windowing::Sgan => "unique",
                Windowing::Strict => "evenly spaced",
            },
            p.stride,
            p.min_peds,
            if p.stride == 1 && p.min_peds == 2 && p.windowing == Windowing::Sgan {
                ""
            } else {
                "; not the SGAN defaults"
            },
            p.obs_len,
            p.pred_len,
            p.dt,
            train.len(),
            val.len(),
            test.len()
        );
        Ok(skips.into_splits(train, val, test, protocol))
    }

    fn describe(&self) -> String {
        super::loader::describe("eth_ucy", &self.root, &self.p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;

    /// `raw/<scene>/{train,val,test}` with one file each.
    fn tree(files: [(&str, String); 3]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for (split, text) in files {
            let d = dir.path().join("eth").join(split);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(format!("f_{split}.txt")), text).unwrap();
        }
        dir
    }

    /// Pedestrians walking in straight lines; `peds` = (id, first frame index, frames).
    fn walkers(peds: &[(i64, i64, i64)]) -> String {
        let mut s = String::new();
        for f in 0..40 {
            for &(id, a, n) in peds {
                if f >= a && f < a + n {
                    let _ = writeln!(s, "{}\t{id}.0\t{}\t{}", f * 10, f as f64 * 0.5, id as f64);
                }
            }
        }
        s
    }

    fn load(dir: &Path, p: Params) -> PluginResult<Splits> {
        EthUcy {
            root: dir.to_path_buf(),
            p: Params {
                root: "x".into(),
                ..p
            },
        }
        .load()
    }

    #[test]
    fn sgan_windows_and_skips() {
        // Peds 1 and 2 over 25 frames: 6 windows of 20; ped 3 too short (10 frames).
        let good = walkers(&[(1, 0, 25), (2, 0, 25), (3, 5, 10)]);
        let dir = tree([
            ("train", good.clone()),
            ("val", good.clone()),
            ("test", good),
        ]);
        let s = load(dir.path(), Params::default()).unwrap();
        assert_eq!(s.test.len(), 12);
        assert_eq!(s.test.obs_len, 8);
        // Agent frame: last observed point at the origin; future along +x at 0.5 m/step.
        assert_eq!(&s.test.history_of(0)[14..16], &[0.0, 0.0]);
        assert!((s.test.future_of(0)[22] - 6.0).abs() < 1e-12);
        let nb = s.test.neighbours.as_ref().unwrap();
        assert_eq!(nb.mask.iter().filter(|&&m| m).count(), 12);
        assert!(s.test.timestamp.windows(2).all(|w| w[0] <= w[1]));
        let skipped: HashMap<_, _> = s.info.skipped.iter().cloned().collect();
        // Ped 3 in each of the three splits.
        assert_eq!(
            skipped["pedestrian tracks shorter than 20 frames (sgan)"],
            3
        );
        assert!(
            s.info.protocol.contains("Social-GAN"),
            "{}",
            s.info.protocol
        );
    }

    #[test]
    fn single_pedestrian_windows_are_dropped_and_empty_split_fails() {
        let good = walkers(&[(1, 0, 25), (2, 0, 25)]);
        let lonely = walkers(&[(1, 0, 30)]);
        let dir = tree([("train", good.clone()), ("val", good), ("test", lonely)]);
        let e = load(dir.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("test split is empty"), "{e}");
        assert!(e.contains("eth/test"), "{e}");
        // With min_peds 1 the lonely pedestrian counts.
        let s = load(
            dir.path(),
            Params {
                min_peds: 1,
                ..Params::default()
            },
        )
        .unwrap();
        assert_eq!(s.test.len(), 11);
        assert!(s.info.protocol.contains("not the SGAN defaults"));
    }

    #[test]
    fn strict_windowing_drops_frame_jumps() {
        // A jump of 60 frame ids after frame index 10: sgan keeps it, strict does not.
        let text: String = walkers(&[(1, 0, 22), (2, 0, 22)])
            .lines()
            .map(|l| {
                let mut f: Vec<String> = l.split('\t').map(String::from).collect();
                let fr: i64 = f[0].parse().unwrap();
                if fr > 100 {
                    f[0] = (fr + 50).to_string();
                }
                f.join("\t") + "\n"
            })
            .collect();
        let dir = tree([
            ("train", text.clone()),
            ("val", text.clone()),
            ("test", text),
        ]);
        assert_eq!(load(dir.path(), Params::default()).unwrap().test.len(), 6);
        let e = load(
            dir.path(),
            Params {
                windowing: Windowing::Strict,
                ..Params::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("split is empty"), "{e}");
    }

    fn bad(text: &str) -> String {
        let good = walkers(&[(1, 0, 25), (2, 0, 25)]);
        let dir = tree([
            ("train", text.to_string()),
            ("val", good.clone()),
            ("test", good),
        ]);
        let e = load(dir.path(), Params::default()).unwrap_err();
        assert!(e.is_bad_input());
        e.to_string()
    }

    #[test]
    fn malformed_files_name_file_line_and_reason() {
        let e = bad("0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n");
        assert!(e.contains("f_train.txt:line 2: x is not a number"), "{e}");
        let e = bad("0 1 1.0 2.0\n10 1 NaN 2.0\n");
        assert!(e.contains("line 2: x is NaN or infinite"), "{e}");
        let e = bad("0 1 1.0 inf\n");
        assert!(e.contains("line 1: y is NaN or infinite"), "{e}");
        let e = bad("0 1 1.0\n");
        assert!(e.contains("line 1: expected 4 fields"), "{e}");
        let e = bad("0 1 1 1\n0 1 2 2\n");
        assert!(
            e.contains("line 2: pedestrian 1 appears twice in frame 0"),
            "{e}"
        );
        let e = bad("0.5 1 1 1\n");
        assert!(e.contains("frame must be an integer"), "{e}");
        let e = bad("\n\n");
        assert!(e.contains("no observations"), "{e}");
    }

    #[test]
    fn empty_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        for s in ["train", "val", "test"] {
            std::fs::create_dir_all(dir.path().join("eth").join(s)).unwrap();
        }
        let e = load(dir.path(), Params::default()).unwrap_err().to_string();
        assert!(e.contains("no *.txt files"), "{e}");
    }
}
