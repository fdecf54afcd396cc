//! Argoverse 1 CSV loading throughput on the shipped sample (issue 6).
//! Run with `cargo bench --bench loaders`; set `CUQDS_DATA` to use another data folder.
//! Prints MB/s and sequences/s for one thread (parse only) and for the full parallel
//! `argoverse1` load (parse + split + assemble), and extrapolates both to the full
//! Argoverse 1 training split (205,942 sequences) at the sample's mean file size.
use cuqds::contract::{BuildCtx, PluginSpec};
use cuqds::plugins::datasets::argoverse1;
use cuqds::plugins::DATASETS;
use std::path::{Path, PathBuf};
use std::time::Instant;

const FULL_TRAIN: f64 = 205_942.0;

fn csv_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir)
        .expect("readable data folder")
        .flatten()
    {
        let p = e.path();
        if p.is_dir() {
            csv_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "csv") {
            out.push(p);
        }
    }
}

fn main() {
    let root = std::env::var_os("CUQDS_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("argoverse1_sample");
    if !root.is_dir() {
        println!("loaders bench skipped: {} is missing", root.display());
        return;
    }
    let mut files = Vec::new();
    csv_files(&root, &mut files);
    let bytes: u64 = files.iter().map(|f| f.metadata().unwrap().len()).sum();
    let n = files.len() as f64;
    let mb = bytes as f64 / 1e6;
    println!(
        "{} CSV files, {:.2} MB (mean {:.1} kB per sequence), {} rayon threads",
        files.len(),
        mb,
        bytes as f64 / n / 1e3,
        rayon::current_num_threads()
    );
    let reps = 5;
    // One thread, parse only (files are in the page cache after the first pass).
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        for f in &files {
            std::hint::black_box(argoverse1::parse_file(f, 20, 30).expect("valid file"));
        }
        best = best.min(t0.elapsed().as_secs_f64());
    }
    report("parse, 1 thread", mb, n, best);
    // The whole plugin: parallel parse, time split, frame transform, neighbours.
    let ctx = BuildCtx::standalone("dataset");
    let spec = PluginSpec {
        name: "argoverse1".into(),
        params: serde_yaml::from_str(&format!("{{root: '{}'}}", root.display())).unwrap(),
    };
    let ds = DATASETS.build(&spec, &ctx).expect("argoverse1 builds");
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        std::hint::black_box(ds.load().expect("sample loads"));
        best = best.min(t0.elapsed().as_secs_f64());
    }
    report("argoverse1 load, parallel", mb, n, best);
}

fn report(what: &str, mb: f64, n: f64, secs: f64) {
    let seq_s = n / secs;
    println!(
        "{what:<28} {:>8.1} MB/s {:>10.0} sequences/s  → full train split (205,942 seq, ≈{:.1} GB): ≈{:.0} s",
        mb / secs,
        seq_s,
        FULL_TRAIN * mb / n / 1e3,
        FULL_TRAIN / seq_s
    );
}
