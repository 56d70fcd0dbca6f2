//! The sparse fine stage against the dense one (issue 22, must show 3), shared by the parity
//! tests of both architectures and the default model's test: the same matches, bit for bit,
//! under settings that leave many, few and single windows, on one task and on two (the images
//! side by side).
#![allow(dead_code)]

use matchgs::threads::ScopedThreads;
use matchgs_core::{FineStage, GrayImage, Inspector, Match, MatchOptions, MatchStats, Model, Parallel, Sequential};

/// The fine FPN work each image reported.
#[derive(Default)]
struct Work([(u64, u64); 2]);

impl Inspector for Work {
    fn fine_fpn_work(&mut self, image: usize, computed: u64, dense: u64) {
        self.0[image] = (computed, dense);
    }
}

/// What [`compare`] found.
pub struct Report {
    /// One line per setting whose sparse matches differ from the dense ones.
    pub failures: Vec<String>,
    /// The share of the dense fine FPN work the sparse runs computed, per setting (both images).
    pub shares: Vec<(String, f64)>,
}

fn run(
    model: &Model,
    img: [&GrayImage; 2],
    opts: &MatchOptions,
    capacity: usize,
    par: &dyn Parallel,
) -> (MatchStats, Vec<Match>, f64) {
    let (g0, g1) = (img[0], img[1]);
    let len =
        matchgs_core::workspace_len_tasks(model.config(), (g0.height, g0.width), (g1.height, g1.width), par.tasks())
            .expect("workspace");
    let mut ws = vec![0u8; len];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; capacity];
    let mut work = Work::default();
    let st = model.match_pair_with(g0, g1, opts, &mut ws, &mut out, &mut work, par).expect("match");
    out.truncate(st.written);
    let (c, d) = work.0.iter().fold((0, 0), |(c, d), w| (c + w.0, d + w.1));
    (st, out, if d == 0 { 1.0 } else { c as f64 / d as f64 })
}

fn bits(m: &Match) -> [u32; 7] {
    [m.x0.to_bits(), m.y0.to_bits(), m.x1.to_bits(), m.y1.to_bits(), m.confidence.to_bits(), m.i, m.j]
}

/// Matches `img` with `base` options and variants (threshold 0, a threshold keeping the top 3 % of
/// the matches of `base`,
/// room for 1 and 5 matches, two tasks; without `every_setting` only the first and the last),
/// each sparse and dense; a dense run must report the dense work, and every sparse run the same
/// stats and match bits as its dense twin.
pub fn compare(model: &Model, img: [&GrayImage; 2], base: MatchOptions, every_setting: bool) -> Report {
    let all = (img[0].height / 8) * (img[0].width / 8);
    let two = ScopedThreads::new(2);
    let given = run(model, img, &MatchOptions { fine: FineStage::Dense, ..base }, all, &Sequential);
    let mut conf: Vec<f32> = given.1.iter().map(|m| m.confidence).collect();
    conf.sort_by(f32::total_cmp);
    let top = conf.get(conf.len() * 97 / 100).copied().unwrap_or(base.threshold);
    let settings: [(&str, MatchOptions, usize, &dyn Parallel); 6] = [
        ("given options", base, all, &Sequential),
        ("threshold 0", MatchOptions { threshold: 0.0, ..base }, all, &Sequential),
        ("top 3 %", MatchOptions { threshold: top, ..base }, all, &Sequential),
        ("room for 1", base, 1, &Sequential),
        ("room for 5", MatchOptions { threshold: 0.0, ..base }, 5, &Sequential),
        ("two tasks, top 3 %", MatchOptions { threshold: top, ..base }, all, &two),
    ];
    let mut report = Report { failures: Vec::new(), shares: Vec::new() };
    for (k, (name, opts, capacity, par)) in settings.into_iter().enumerate() {
        if !every_setting && k != 0 && k != 5 {
            continue;
        }
        let dense = match k {
            0 => (given.0, given.1.clone(), given.2),
            _ => run(model, img, &MatchOptions { fine: FineStage::Dense, ..opts }, capacity, par),
        };
        let sparse = run(model, img, &MatchOptions { fine: FineStage::Sparse, ..opts }, capacity, par);
        if dense.2 != 1.0 {
            report.failures.push(format!("{name}: the dense pass reports {:.4} of the dense work", dense.2));
        }
        if sparse.0 != dense.0 {
            report.failures.push(format!("{name}: stats {:?} sparse, {:?} dense", sparse.0, dense.0));
        }
        let differ = sparse.1.iter().zip(&dense.1).filter(|(s, d)| bits(s) != bits(d)).count();
        if differ > 0 || sparse.1.len() != dense.1.len() {
            report.failures.push(format!(
                "{name}: {differ} of {} matches differ ({} sparse, {} dense)",
                dense.1.len(),
                sparse.1.len(),
                dense.1.len()
            ));
        }
        report.shares.push((name.to_string(), sparse.2));
    }
    report
}

/// Matches each frame of `frames` (one size) against the previous one, and the last also against
/// the first, through a [`matchgs_core::Stream`] of three slots, and the same pairs with the
/// pairwise call, on two tasks (and one, with `one_task`); returns the failures and the matches
/// compared.
pub fn compare_stream(model: &Model, frames: &[GrayImage], opts: MatchOptions, one_task: bool) -> (Vec<String>, usize) {
    let (h, w) = (frames[0].height, frames[0].width);
    let two = ScopedThreads::new(2);
    let mut failures = Vec::new();
    let mut compared = 0;
    let executors: &[&dyn Parallel] = if one_task { &[&Sequential, &two] } else { &[&two] };
    for &par in executors {
        let len = matchgs_core::stream_workspace_len(model.config(), (h, w), 3, par.tasks()).expect("stream workspace");
        let mut ws = vec![0u8; len];
        let mut stream = matchgs_core::Stream::new(model, (h, w), 3, par.tasks(), &mut ws).expect("stream");
        stream.put(0, &frames[0], par).expect("put");
        stream.put(1, &frames[0], par).expect("put");
        for k in 1..frames.len() {
            let (prev, cur) = (1 + (k - 1) % 2, 1 + k % 2);
            stream.put(cur, &frames[k], par).expect("put");
            let last = k + 1 == frames.len();
            for (slot, first) in [(prev, k - 1), (0, 0)].into_iter().take(if last { 2 } else { 1 }) {
                let mut out =
                    vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; h * w / 64];
                let st = stream
                    .match_frames(slot, cur, &opts, &mut out, &mut matchgs_core::NoInspector, par)
                    .expect("match");
                out.truncate(st.written);
                let (want_st, want, _) = run(model, [&frames[first], &frames[k]], &opts, h * w / 64, par);
                let same =
                    st == want_st && out.len() == want.len() && out.iter().zip(&want).all(|(a, b)| bits(a) == bits(b));
                if !same {
                    failures
                        .push(format!("{} task(s), frame {k} against frame {first}: the stream differs", par.tasks()));
                }
                compared += want.len();
            }
        }
    }
    (failures, compared)
}
