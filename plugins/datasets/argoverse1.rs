//! `argoverse1`: Argoverse 1 motion-forecasting CSVs (SPEC §2).
//!
//! One file per sequence, header `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME` (columns
//! found by name), exactly one `AGENT` track. The sample is the agent: its first L
//! steps are the history, the next J the future (a file whose agent has fewer than
//! L + J steps, e.g. a test-split file, is skipped and counted). Neighbours are the
//! `AV` and `OTHERS` tracks observed at the agent's last observed timestamp; their
//! missing earlier steps (OTHERS have gaps) are interpolated or held (see
//! [`loader::fill_gaps`]); the nearest `max_neighbours` are kept.
//!
//! Files are read in parallel (rayon), each worker holding one file's text at a time,
//! so a directory of 200k sequences never has all raw text in memory. Sequence ids are
//! the integer file names; the stream order is the agent's last observed timestamp.
//!
//! Splits (`split.kind`): `time` (fractions of the time-ordered sequences), `city`
//! (train and validation from some cities, validation = the latest `val_fraction`
//! of them in time; test = the other cities: the natural shift), `files` (explicit
//! lists of sequence names, inline or in a text file with one name per line).
use super::loader::{self, Fractions, RawSample, Skips};
use super::Frame;
use cuqds_contract::{
    defaults, Dataset, Plugin, PluginError, PluginResult, Problems, Splits, Trajectories, D,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

pub const COLUMNS: [&str; 6] = [
    "TIMESTAMP",
    "TRACK_ID",
    "OBJECT_TYPE",
    "X",
    "Y",
    "CITY_NAME",
];

pub const PLUGIN: Plugin<dyn Dataset> = Plugin {
    summary: "Argoverse 1 forecasting CSVs; splits by time, city (natural shift) or file lists",
    defaults: defaults::<Params>,
    build: |raw, ctx| {
        let p: Params = ctx.params(raw)?;
        let mut c = ctx.checker();
        c.require(
            "root",
            !p.root.is_empty(),
            "the path of a directory of CSV files",
            "\"\"",
        );
        c.at_least("obs_len", p.obs_len, 2);
        c.at_least("pred_len", p.pred_len, 1);
        c.positive("dt", p.dt);
        match &p.split {
            Split::Time(f) => f.check(&mut c, "split"),
            Split::City {
                train,
                test,
                val_fraction,
            } => {
                c.require("split.train", !train.is_empty(), "at least one city", "[]");
                c.require("split.test", !test.is_empty(), "at least one city", "[]");
                c.between("split.val_fraction", *val_fraction, 0.0, 1.0);
            }
            Split::Files { .. } => {}
        }
        c.finish()?;
        let split = match p.split.clone() {
            Split::Files { train, val, test } => {
                let mut problems = Problems::default();
                let mut names = |n: Names, key: &str| -> HashSet<String> {
                    match n.resolve(ctx) {
                        Ok(v) => v,
                        Err(e) => {
                            problems.push(cuqds_contract::params::join(&ctx.path, key), e);
                            HashSet::new()
                        }
                    }
                };
                let r = ResolvedSplit::Files([
                    names(train, "split.train"),
                    names(val, "split.val"),
                    names(test, "split.test"),
                ]);
                problems.into_result(r)?
            }
            other => ResolvedSplit::Rule(other),
        };
        Ok(Box::new(Argoverse1 {
            root: ctx.resolve(&p.root),
            p,
            split,
        }))
    },
};

/// A list of sequence names (`2645` or `2645.csv`), or the path of a text file with one
/// name per line. In a list, a name may be written as an integer (`[2645, 2646]`), as
/// sequence ids are.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Names {
    List(Vec<String>),
    File(String),
}

// By hand rather than `#[serde(untagged)]`: untagged cannot read an integer as a
// `String`, and its error ("data did not match any variant") names neither the bad item
// nor what was expected.
impl<'de> Deserialize<'de> for Names {
    fn deserialize<De: serde::Deserializer<'de>>(d: De) -> Result<Self, De::Error> {
        d.deserialize_any(NamesVisitor)
    }
}

struct NamesVisitor;

impl<'de> serde::de::Visitor<'de> for NamesVisitor {
    type Value = Names;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a list of sequence names (strings or integers) or the path of a text file with one name per line")
    }
    fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Names, E> {
        Ok(Names::File(v.to_string()))
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Names, A::Error> {
        let mut names = Vec::new();
        loop {
            // Which item is bad: the path of a value inside `split` is not tracked.
            let item = seq
                .next_element::<Name>()
                .map_err(|e| serde::de::Error::custom(format_args!("item {}: {e}", names.len())))?;
            match item {
                Some(Name(n)) => names.push(n),
                None => return Ok(Names::List(names)),
            }
        }
    }
}

/// One name of a [`Names`] list: a string or an integer, kept as its text.
struct Name(String);

impl<'de> Deserialize<'de> for Name {
    fn deserialize<De: serde::Deserializer<'de>>(d: De) -> Result<Self, De::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Name;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a sequence name (a string or an integer)")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Name, E> {
                Ok(Name(v.to_string()))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Name, E> {
                Ok(Name(v.to_string()))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Name, E> {
                Ok(Name(v.to_string()))
            }
        }
        d.deserialize_any(V)
    }
}

impl Default for Names {
    fn default() -> Self {
        Names::List(Vec::new())
    }
}

fn stem(name: &str) -> String {
    let n = name.trim();
    n.strip_suffix(".csv").unwrap_or(n).to_string()
}

impl Names {
    fn resolve(self, ctx: &cuqds_contract::BuildCtx) -> Result<HashSet<String>, String> {
        match self {
            Names::List(v) => Ok(v.iter().map(|s| stem(s)).collect()),
            Names::File(f) => {
                let path = ctx.resolve(&f);
                let text = std::fs::read_to_string(&path)
                    .map_err(|e| format!("cannot read the list {}: {e}", path.display()))?;
                Ok(text
                    .lines()
                    .filter(|l| !l.trim().is_empty())
                    .map(stem)
                    .collect())
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Split {
    /// Fractions of the sequences in time order.
    Time(Fractions),
    /// Train/val on `train` cities (val = the latest `val_fraction` in time), test on
    /// `test` cities.
    City {
        train: Vec<String>,
        test: Vec<String>,
        val_fraction: f64,
    },
    /// Explicit lists of sequence names.
    Files {
        train: Names,
        val: Names,
        test: Names,
    },
}

#[derive(Debug, Clone)]
enum ResolvedSplit {
    Rule(Split),
    Files([HashSet<String>; 3]),
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Directory of `<id>.csv` files (relative to the config file).
    pub root: String,
    /// Also read CSV files in subdirectories.
    pub recursive: bool,
    pub obs_len: usize,
    pub pred_len: usize,
    /// Seconds per step (Argoverse 1 is sampled at about 10 Hz).
    pub dt: f64,
    pub frame: Frame,
    /// Neighbour slots per sample (nearest kept; 0 = no neighbours).
    pub max_neighbours: usize,
    pub split: Split,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            root: String::new(),
            recursive: true,
            obs_len: 20,
            pred_len: 30,
            dt: 0.1,
            frame: Frame::Agent,
            max_neighbours: 10,
            split: Split::Time(Fractions::default()),
        }
    }
}

pub struct Argoverse1 {
    p: Params,
    root: PathBuf,
    split: ResolvedSplit,
}

/// One parsed sequence file.
#[derive(Debug)]
pub struct Sequence {
    pub name: String,
    pub city: String,
    /// `None` when the agent track is too short for the window.
    pub sample: Option<RawSample>,
}

fn err(file: &Path, line: Option<usize>, reason: impl Into<String>) -> PluginError {
    PluginError::input(file.display(), line.map(|l| format!("line {l}")), reason)
}

/// Parse one CSV file (public for the loader benchmark).
pub fn parse_file(path: &Path, obs_len: usize, pred_len: usize) -> PluginResult<Sequence> {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let id: u64 = name
        .parse()
        .map_err(|_| err(path, None, "the file name is not an integer sequence id"))?;
    let text =
        std::fs::read_to_string(path).map_err(|e| err(path, None, format!("cannot read: {e}")))?;
    let rows = Rows::read(path, &text)?;
    let city = rows
        .city
        .ok_or_else(|| err(path, None, "no data rows after the header"))?;
    let agent = the_agent(path, &rows.agents)?;
    let mut a = rows.tracks[agent].clone();
    a.sort_by(|p, q| p.0.total_cmp(&q.0));
    if let Some(w) = a.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(err(
            path,
            Some(w[1].3),
            format!(
                "the AGENT track has two rows at TIMESTAMP {} (also line {})",
                w[1].0, w[0].3
            ),
        ));
    }
    let seq = obs_len + pred_len;
    if a.len() < seq {
        return Ok(Sequence {
            name,
            city: city.to_string(),
            sample: None,
        });
    }
    let points: Vec<f64> = a[..seq].iter().flat_map(|r| [r.1, r.2]).collect();
    let neighbours = rows.neighbours(agent, &a[..obs_len]);
    Ok(Sequence {
        name,
        city: city.to_string(),
        sample: Some(RawSample {
            id,
            scene: city.to_string(),
            timestamp: a[obs_len - 1].0,
            points,
            neighbours,
        }),
    })
}

/// One row of a track: (timestamp, x, y, line).
type Row = (f64, f64, f64, usize);

/// The rows of one sequence file, by track.
struct Rows<'a> {
    tracks: BTreeMap<&'a str, Vec<Row>>,
    /// Track ids in order of first appearance.
    order: Vec<&'a str>,
    agents: Vec<&'a str>,
    city: Option<&'a str>,
}

impl<'a> Rows<'a> {
    /// Check the header and every row (field count, numbers, one city, object types).
    fn read(path: &Path, text: &'a str) -> PluginResult<Rows<'a>> {
        let mut lines = text.lines().enumerate();
        let header = lines
            .next()
            .map(|(_, h)| h)
            .ok_or_else(|| err(path, Some(1), "empty file: no header"))?;
        let (at, ncols) = header_columns(path, header)?;
        let mut rows = Rows {
            tracks: BTreeMap::new(),
            order: Vec::new(),
            agents: Vec::new(),
            city: None,
        };
        for (i, line) in lines {
            if !line.trim().is_empty() {
                rows.push(path, i + 1, line, &at, ncols)?;
            }
        }
        Ok(rows)
    }

    fn push(
        &mut self,
        path: &Path,
        ln: usize,
        line: &'a str,
        at: &[usize; 6],
        ncols: usize,
    ) -> PluginResult<()> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != ncols {
            let why = format!("expected {ncols} fields, found {}", f.len());
            return Err(err(path, Some(ln), why));
        }
        let ts = loader::coordinate(f[at[0]], path, ln, "TIMESTAMP")?;
        let track = f[at[1]].trim();
        let kind = f[at[2]].trim();
        let x = loader::coordinate(f[at[3]], path, ln, "X")?;
        let y = loader::coordinate(f[at[4]], path, ln, "Y")?;
        let c = f[at[5]].trim();
        match self.city {
            None => self.city = Some(c),
            Some(prev) if prev != c => {
                let why = format!("CITY_NAME `{c}` differs from `{prev}` of earlier rows");
                return Err(err(path, Some(ln), why));
            }
            _ => {}
        }
        match kind {
            "AGENT" if !self.agents.contains(&track) => self.agents.push(track),
            "AGENT" | "AV" | "OTHERS" => {}
            other => {
                let why = format!("OBJECT_TYPE `{other}` is not AGENT, AV or OTHERS");
                return Err(err(path, Some(ln), why));
            }
        }
        let t = self.tracks.entry(track).or_default();
        if t.is_empty() {
            self.order.push(track);
        }
        t.push((ts, x, y, ln));
        Ok(())
    }

    /// The other tracks' histories at the agent's observed timestamps (`observed`),
    /// gaps filled; a neighbour must be there when the prediction is made.
    fn neighbours(&self, agent: &str, observed: &[Row]) -> Vec<Vec<f64>> {
        let obs_len = observed.len();
        let step: HashMap<u64, usize> = observed
            .iter()
            .enumerate()
            .map(|(k, r)| (r.0.to_bits(), k))
            .collect();
        let mut out = Vec::new();
        for &track in self.order.iter().filter(|&&t| t != agent) {
            let mut h = vec![0.0; obs_len * D];
            let mut present = vec![false; obs_len];
            for r in &self.tracks[track] {
                if let Some(&k) = step.get(&r.0.to_bits()) {
                    h[k * D] = r.1;
                    h[k * D + 1] = r.2;
                    present[k] = true;
                }
            }
            if present[obs_len - 1] {
                loader::fill_gaps(&mut h, &present);
                out.push(h);
            }
        }
        out
    }
}

/// The position of each of [`COLUMNS`] in the header, and the number of columns.
fn header_columns(path: &Path, header: &str) -> PluginResult<([usize; 6], usize)> {
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let mut at = [0usize; 6];
    for (k, c) in COLUMNS.iter().enumerate() {
        at[k] = cols.iter().position(|h| h == c).ok_or_else(|| {
            let want = COLUMNS.join(",");
            let why = format!("the header lacks column {c}; expected {want} (found `{header}`)");
            err(path, Some(1), why)
        })?;
    }
    Ok((at, cols.len()))
}

/// The one AGENT track of a sequence.
fn the_agent<'a>(path: &Path, agents: &[&'a str]) -> PluginResult<&'a str> {
    match agents {
        [a] => Ok(a),
        [] => Err(err(path, None, "no AGENT track (exactly one is required)")),
        many => Err(err(
            path,
            None,
            format!(
                "{} AGENT tracks ({}); exactly one is required",
                many.len(),
                many.join(", ")
            ),
        )),
    }
}

impl Argoverse1 {
    fn assemble(&self, samples: Vec<RawSample>, skips: &mut Skips) -> Trajectories {
        let p = &self.p;
        let (t, dropped) = loader::assemble(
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
        t
    }

    /// The usable sequences (name, sample) in train / validation / test by the split
    /// rule, with the rule's description.
    fn split(
        &self,
        usable: Vec<(String, RawSample)>,
        skips: &mut Skips,
    ) -> PluginResult<(String, [Vec<RawSample>; 3])> {
        Ok(match &self.split {
            ResolvedSplit::Rule(Split::Time(f)) => (
                format!(
                    "split by time: first {} / next {} / last {} of the sequences",
                    f.train, f.val, f.test
                ),
                loader::split_by_time(usable.into_iter().map(|x| x.1).collect(), f),
            ),
            ResolvedSplit::Rule(Split::City {
                train,
                test,
                val_fraction,
            }) => {
                let samples = usable.into_iter().map(|x| x.1);
                let (parts, other) = loader::split_by_city(samples, train, test, *val_fraction);
                skips.add(
                    "sequences of a city in neither split.train nor split.test",
                    other,
                );
                let rule = format!(
                    "split by city: train/val on {} (val = latest {val_fraction} in time), test on {}",
                    train.join("+"),
                    test.join("+")
                );
                (rule, parts)
            }
            ResolvedSplit::Rule(Split::Files { .. }) => unreachable!("resolved at build time"),
            ResolvedSplit::Files(lists) => {
                let mut parts: [Vec<RawSample>; 3] = Default::default();
                let mut unlisted = 0;
                for (name, s) in usable {
                    let hits: Vec<usize> = (0..3).filter(|&k| lists[k].contains(&name)).collect();
                    match hits.as_slice() {
                        [k] => parts[*k].push(s),
                        [] => unlisted += 1,
                        _ => {
                            return Err(PluginError::input(
                                self.root.display(),
                                None,
                                format!("sequence {name} is listed in more than one split"),
                            ))
                        }
                    }
                }
                skips.add("sequences in none of the split lists", unlisted);
                ("split by file lists".to_string(), parts)
            }
        })
    }
}

impl Dataset for Argoverse1 {
    fn load(&self) -> PluginResult<Splits> {
        let p = &self.p;
        let mut files = loader::list_files(&self.root, "csv", p.recursive)?;
        // Integer file-name order; ties (same name in two folders) are an error below.
        files.sort_by_key(|f| {
            (
                f.file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse::<u64>().ok()),
                f.clone(),
            )
        });
        let seqs: Vec<Sequence> = files
            .par_iter()
            .map(|f| parse_file(f, p.obs_len, p.pred_len))
            .collect::<PluginResult<_>>()?;
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, s) in seqs.iter().enumerate() {
            if let Some(j) = seen.insert(&s.name, i) {
                return Err(PluginError::input(
                    files[i].display(),
                    None,
                    format!("sequence id {} also in {}", s.name, files[j].display()),
                ));
            }
        }
        let mut skips = Skips::default();
        let mut cities: BTreeMap<String, usize> = BTreeMap::new();
        for s in &seqs {
            *cities.entry(s.city.clone()).or_default() += 1;
        }
        skips.add(
            format!(
                "sequences whose AGENT track is shorter than {} steps",
                p.obs_len + p.pred_len
            ),
            seqs.iter().filter(|s| s.sample.is_none()).count(),
        );
        let usable: Vec<(String, RawSample)> = seqs
            .into_iter()
            .filter_map(|s| s.sample.map(|x| (s.name, x)))
            .collect();
        let (rule, parts) = self.split(usable, &mut skips)?;
        let [tr, va, te] = parts;
        for (name, part) in [("train", &tr), ("validation", &va), ("test", &te)] {
            if part.is_empty() {
                return Err(loader::empty_split(&self.root, name, &rule));
            }
        }
        let train = self.assemble(tr, &mut skips);
        let val = self.assemble(va, &mut skips);
        let test = self.assemble(te, &mut skips);
        let protocol = format!(
            "Argoverse 1 forecasting CSVs ({} sequences: {}); {rule}; L={} J={} dt={}s, frame {:?}; {}/{}/{} samples",
            cities.values().sum::<usize>(),
            cities
                .iter()
                .map(|(c, n)| format!("{n} {c}"))
                .collect::<Vec<_>>()
                .join(", "),
            p.obs_len,
            p.pred_len,
            p.dt,
            p.frame,
            train.len(),
            val.len(),
            test.len()
        );
        Ok(skips.into_splits(train, val, test, protocol))
    }

    fn describe(&self) -> String {
        super::loader::describe("argoverse1", &self.root, &self.p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;

    /// A sequence: agent along +x at 1 m/step, an AV beside it, an OTHERS track with a
    /// gap; `steps` timestamps starting at `t0`.
    fn csv(t0: f64, steps: usize, city: &str) -> String {
        let mut s = String::from("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n");
        for k in 0..steps {
            let t = t0 + k as f64 * 0.1;
            let _ = writeln!(s, "{t},a,AGENT,{},0,{city}", k as f64);
            let _ = writeln!(s, "{t},av,AV,{},5,{city}", k as f64);
            if k != 3 {
                let _ = writeln!(s, "{t},o,OTHERS,{},-2,{city}", 2.0 * k as f64);
            }
        }
        s
    }

    fn dir_with(files: &[(&str, String)]) -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        for (n, t) in files {
            std::fs::write(d.path().join(n), t).unwrap();
        }
        d
    }

    fn load(dir: &Path, split: Split) -> PluginResult<Splits> {
        Argoverse1 {
            root: dir.to_path_buf(),
            p: Params {
                root: "x".into(),
                obs_len: 4,
                pred_len: 6,
                split: split.clone(),
                ..Params::default()
            },
            split: match split {
                Split::Files { train, val, test } => {
                    let f = |n: Names| match n {
                        Names::List(v) => v.iter().map(|s| stem(s)).collect(),
                        Names::File(_) => unreachable!(),
                    };
                    ResolvedSplit::Files([f(train), f(val), f(test)])
                }
                s => ResolvedSplit::Rule(s),
            },
        }
        .load()
    }

    fn city_split() -> Split {
        Split::City {
            train: vec!["MIA".into()],
            test: vec!["PIT".into()],
            val_fraction: 0.5,
        }
    }

    #[test]
    fn city_split_frames_neighbours_and_skips() {
        let d = dir_with(&[
            ("1.csv", csv(10.0, 12, "MIA")),
            ("2.csv", csv(5.0, 12, "MIA")),
            ("3.csv", csv(1.0, 12, "PIT")),
            ("4.csv", csv(2.0, 3, "PIT")),
        ]);
        let s = load(d.path(), city_split()).unwrap();
        // MIA: 2 (t=5) is earlier than 1 (t=10): train = [2], val = [1].
        assert_eq!(
            (s.train.ids.clone(), s.val.ids.clone(), s.test.ids.clone()),
            (vec![2], vec![1], vec![3])
        );
        assert_eq!(s.test.scene_names, vec!["PIT"]);
        // Agent frame: last observed (3, 0) at the origin; future at +1 m per step.
        assert_eq!(&s.test.history_of(0)[6..8], &[0.0, 0.0]);
        assert_eq!(&s.test.future_of(0)[..2], &[1.0, 0.0]);
        assert!((s.test.timestamp[0] - 1.3).abs() < 1e-12);
        let nb = s.test.neighbours.as_ref().unwrap();
        // OTHERS misses the last observed step (k = 3): not a neighbour; the AV is.
        assert_eq!(&nb.mask[..3], &[true, false, false]);
        assert_eq!(&nb.history[6..8], &[0.0, 5.0]);
        let sk: HashMap<_, _> = s.info.skipped.iter().cloned().collect();
        assert_eq!(
            sk["sequences whose AGENT track is shorter than 10 steps"],
            1
        );
        assert!(
            s.info.protocol.contains("split by city"),
            "{}",
            s.info.protocol
        );
    }

    #[test]
    fn gaps_in_others_are_interpolated() {
        // With obs_len 6 the OTHERS track is present at the last observed step (5) and
        // missing at step 3: interpolated between (4,-2) and (8,-2).
        let d = dir_with(&[("7.csv", csv(0.0, 12, "MIA"))]);
        let seq = parse_file(&d.path().join("7.csv"), 6, 6).unwrap();
        let s = seq.sample.unwrap();
        assert_eq!(s.neighbours.len(), 2);
        let o = &s.neighbours[1];
        assert_eq!(&o[6..8], &[6.0, -2.0]);
    }

    #[test]
    fn time_and_file_splits() {
        let d = dir_with(&[
            ("1.csv", csv(3.0, 10, "MIA")),
            ("2.csv", csv(1.0, 10, "PIT")),
            ("3.csv", csv(2.0, 10, "MIA")),
        ]);
        let s = load(
            d.path(),
            Split::Time(Fractions {
                train: 1.0 / 3.0,
                val: 1.0 / 3.0,
                test: 1.0 / 3.0,
            }),
        )
        .unwrap();
        assert_eq!((s.train.ids[0], s.val.ids[0], s.test.ids[0]), (2, 3, 1));
        let s = load(
            d.path(),
            Split::Files {
                train: Names::List(vec!["1.csv".into()]),
                val: Names::List(vec!["2".into()]),
                test: Names::List(vec![]),
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            s.contains("test split is empty (split by file lists)"),
            "{s}"
        );
        let e = load(
            d.path(),
            Split::Files {
                train: Names::List(vec!["1".into(), "2".into()]),
                val: Names::List(vec!["2".into()]),
                test: Names::List(vec!["3".into()]),
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("sequence 2 is listed in more than one split"),
            "{e}"
        );
    }

    fn bad(text: &str) -> String {
        let d = dir_with(&[("9.csv", text.to_string())]);
        let e = parse_file(&d.path().join("9.csv"), 2, 1).unwrap_err();
        assert!(e.is_bad_input());
        e.to_string()
    }

    #[test]
    fn malformed_files_name_file_line_and_reason() {
        let h = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n";
        let e = bad("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME\n0,a,AGENT,1,MIA\n");
        assert!(e.contains("9.csv:line 1: the header lacks column Y"), "{e}");
        let e = bad("");
        assert!(e.contains("empty file: no header"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,0,MIA\nx,a,AGENT,2,0,MIA\n"));
        assert!(e.contains("line 3: TIMESTAMP is not a number: `x`"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,nan,0,MIA\n"));
        assert!(e.contains("line 2: X is NaN or infinite"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,-inf,MIA\n"));
        assert!(e.contains("line 2: Y is NaN or infinite"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,0\n"));
        assert!(e.contains("line 2: expected 6 fields, found 5"), "{e}");
        let e = bad(&format!("{h}0,a,AV,1,0,MIA\n"));
        assert!(e.contains("no AGENT track"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,0,MIA\n0,b,AGENT,1,0,MIA\n"));
        assert!(e.contains("2 AGENT tracks (a, b)"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,0,MIA\n0,a,AGENT,1,0,MIA\n"));
        assert!(
            e.contains("line 3: the AGENT track has two rows at TIMESTAMP 0"),
            "{e}"
        );
        let e = bad(&format!("{h}0,a,CAR,1,0,MIA\n"));
        assert!(e.contains("OBJECT_TYPE `CAR`"), "{e}");
        let e = bad(&format!("{h}0,a,AGENT,1,0,MIA\n1,a,AGENT,1,0,PIT\n"));
        assert!(e.contains("line 3: CITY_NAME `PIT` differs"), "{e}");
        let e = bad(h);
        assert!(e.contains("no data rows"), "{e}");
        // The file name must be a sequence id.
        let d = dir_with(&[("abc.csv", csv(0.0, 10, "MIA"))]);
        let e = parse_file(&d.path().join("abc.csv"), 2, 1)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("abc.csv: the file name is not an integer"),
            "{e}"
        );
    }

    #[test]
    fn file_lists_resolve_against_the_config_directory() {
        let d = dir_with(&[
            ("1.csv", csv(3.0, 10, "MIA")),
            ("2.csv", csv(1.0, 10, "PIT")),
            ("3.csv", csv(2.0, 10, "MIA")),
            ("4.csv", csv(2.0, 10, "MIA")),
            ("train.txt", "1.csv\n\n4\n".into()),
        ]);
        let ctx = cuqds_contract::BuildCtx {
            path: "dataset".into(),
            alpha: 0.1,
            seed: 0,
            base_dir: d.path(),
        };
        let raw = serde_yaml::from_str(
            "{root: ., obs_len: 4, pred_len: 6, split: {kind: files, train: train.txt, val: ['2'], test: ['3']}}",
        )
        .unwrap();
        let s = (PLUGIN.build)(&raw, &ctx).unwrap().load().unwrap();
        assert_eq!(s.train.ids, vec![4, 1]);
        assert_eq!((s.val.ids.clone(), s.test.ids.clone()), (vec![2], vec![3]));
        let raw = serde_yaml::from_str(
            "{root: ., split: {kind: files, train: nope.txt, val: [], test: []}}",
        )
        .unwrap();
        let e = (PLUGIN.build)(&raw, &ctx).err().unwrap();
        assert_eq!(e.0[0].path, "dataset.split.train");
        assert!(
            e.0[0].message.contains("cannot read the list"),
            "{}",
            e.0[0].message
        );
    }

    #[test]
    fn file_lists_take_integer_names_and_say_what_is_wrong_with_a_bad_one() {
        let d = dir_with(&[
            ("1.csv", csv(3.0, 10, "MIA")),
            ("2.csv", csv(1.0, 10, "PIT")),
            ("3.csv", csv(2.0, 10, "MIA")),
        ]);
        let ctx = cuqds_contract::BuildCtx {
            path: "dataset.params".into(),
            alpha: 0.1,
            seed: 0,
            base_dir: d.path(),
        };
        let build = |split: &str| {
            let raw = serde_yaml::from_str(&format!(
                "{{root: ., obs_len: 4, pred_len: 6, split: {{kind: files, {split}}}}}"
            ))
            .unwrap();
            (PLUGIN.build)(&raw, &ctx)
        };
        // As docs/datasets.md promises: integers, strings and `.csv` names mix.
        let s = build("train: ['1.csv', 2], val: ['3'], test: [4]")
            .err()
            .map(|p| p.to_string());
        assert_eq!(s, None);
        let s = build("train: [1], val: [2], test: [3]")
            .ok()
            .unwrap()
            .load()
            .unwrap();
        assert_eq!(
            (s.train.ids, s.val.ids, s.test.ids),
            (vec![1], vec![2], vec![3])
        );
        let e = build("train: [1, 2.5], val: [2], test: [3]")
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("item 1: invalid type: floating point `2.5`, expected a sequence name (a string or an integer)"),
            "{e}"
        );
        let e = build("train: {a: 1}, val: [2], test: [3]")
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("expected a list of sequence names (strings or integers) or the path of a text file"),
            "{e}"
        );
    }

    #[test]
    fn empty_directory_is_an_error() {
        let d = tempfile::tempdir().unwrap();
        let e = load(d.path(), city_split()).unwrap_err().to_string();
        assert!(e.contains("no *.csv files"), "{e}");
    }
}
