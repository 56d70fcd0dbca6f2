//! The C ABI called as C would call it: every argument check, and agreement with the Rust API.

use std::ffi::CStr;
use std::ptr::{null, null_mut};

use matchgs::capi::*;
use matchgs_weights::AlignedVec;

fn data(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/../examples/data/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

/// (width, height, pixels) of a binary PGM.
fn pgm(name: &str) -> (u32, u32, Vec<u8>) {
    let b = data(name);
    let head = String::from_utf8_lossy(&b[..32]).to_string();
    let f: Vec<&str> = head.split_ascii_whitespace().take(4).collect();
    let (w, h): (u32, u32) = (f[1].parse().unwrap(), f[2].parse().unwrap());
    let start = b.len() - (w * h) as usize;
    (w, h, b[start..].to_vec())
}

struct Setup {
    weights: AlignedVec,
    img: [(u32, u32, Vec<u8>); 2],
}

fn setup() -> Setup {
    Setup { weights: AlignedVec::from_bytes(&data("small_random.mgw")), img: [pgm("pair_a.pgm"), pgm("pair_b.pgm")] }
}

fn image(i: &(u32, u32, Vec<u8>)) -> MatchgsImage {
    MatchgsImage { data: i.2.as_ptr(), width: i.0, height: i.1, stride: i.0 }
}

fn open(s: &Setup) -> MatchgsModel {
    let mut m = MatchgsModel::default();
    assert_eq!(unsafe { matchgs_open(s.weights.as_ptr(), s.weights.len(), 1, &mut m) }, MatchgsStatus::Ok);
    m
}

fn ws_len(m: &MatchgsModel, a: &MatchgsImage, b: &MatchgsImage) -> usize {
    let mut n = 0;
    assert_eq!(unsafe { matchgs_workspace_size(m, a.width, a.height, b.width, b.height, &mut n) }, MatchgsStatus::Ok);
    n
}

#[allow(clippy::too_many_arguments)]
fn run(
    m: *const MatchgsModel,
    a: *const MatchgsImage,
    b: *const MatchgsImage,
    opts: *const MatchgsOptions,
    ws: &mut [u8],
    out: &mut [MatchgsMatch],
    total: &mut usize,
) -> MatchgsStatus {
    unsafe { matchgs_match(m, a, b, opts, ws.as_mut_ptr(), ws.len(), out.as_mut_ptr(), out.len(), total) }
}

#[test]
fn version_and_messages_are_static_c_strings() {
    let v = unsafe { CStr::from_ptr(matchgs_version()) }.to_str().unwrap();
    assert_eq!(v, env!("CARGO_PKG_VERSION"));
    for code in -12..=1 {
        let msg = unsafe { CStr::from_ptr(matchgs_error_message(code)) }.to_str().unwrap();
        assert!(!msg.is_empty());
    }
    let unknown = unsafe { CStr::from_ptr(matchgs_error_message(-99)) }.to_str().unwrap();
    assert_eq!(unknown, "unknown status code");
}

#[test]
fn matches_like_the_rust_api_and_respects_capacity() {
    let s = setup();
    let m = open(&s);
    let (a, b) = (image(&s.img[0]), image(&s.img[1]));
    let mut ws = vec![0u8; ws_len(&m, &a, &b)];
    let mut out = vec![MatchgsMatch::default(); 4096];
    let mut total = 0;
    assert_eq!(run(&m, &a, &b, null(), &mut ws, &mut out, &mut total), MatchgsStatus::Ok);
    assert!(total > 0);

    // The Rust API on the same input.
    let file = matchgs_weights::WeightsFile::parse(&s.weights).unwrap();
    let model = matchgs_core::Model::from_weights(&file).unwrap();
    let opts = matchgs_core::MatchOptions::from_config(model.config(), matchgs_core::MatchMode::Full);
    let mut rust_out = vec![matchgs_core::Match { x0: 0., y0: 0., x1: 0., y1: 0., confidence: 0., i: 0, j: 0 }; 4096];
    fn g(i: &(u32, u32, Vec<u8>)) -> matchgs_core::GrayImage<'_> {
        matchgs_core::GrayImage::new(&i.2, i.0 as usize, i.1 as usize)
    }
    let stats = model.match_pair(&g(&s.img[0]), &g(&s.img[1]), &opts, &mut ws, &mut rust_out).unwrap();
    assert_eq!(stats.total, total);
    for (c, r) in out.iter().zip(&rust_out).take(total) {
        assert_eq!((c.x0, c.y0, c.x1, c.y1, c.confidence, c.i, c.j), (r.x0, r.y0, r.x1, r.y1, r.confidence, r.i, r.j));
    }

    // Capacity below the count: the first matches, and the full total.
    let mut small = vec![MatchgsMatch::default(); 3];
    let mut t2 = 0;
    assert_eq!(run(&m, &a, &b, null(), &mut ws, &mut small, &mut t2), MatchgsStatus::Ok);
    assert_eq!(t2, total);
    assert_eq!(&small[..], &out[..3]);
    // Capacity zero with a null array.
    let mut t3 = 0;
    let st = unsafe { matchgs_match(&m, &a, &b, null(), ws.as_mut_ptr(), ws.len(), null_mut(), 0, &mut t3) };
    assert_eq!((st, t3), (MatchgsStatus::Ok, total));

    // Options: opt mode with the model default, and a threshold that keeps fewer matches.
    let mut o = MatchgsOptions { mode: 0, threshold: 0.0, border: 0, refine_radius: 0, fine_dense: 1 };
    assert_eq!(unsafe { matchgs_default_options(&m, 0, &mut o) }, MatchgsStatus::Ok);
    assert_eq!(o.refine_radius, 7, "the default refinement is a 15x15 patch");
    assert_eq!(o.fine_dense, 0, "the default fine stage is sparse");
    o.threshold = 0.9;
    let mut t4 = 0;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t4), MatchgsStatus::Ok);
    assert!(t4 < total);
    o.mode = 7;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t4), MatchgsStatus::InvalidArgument);
    o.mode = 0;
    o.threshold = f32::NAN;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t4), MatchgsStatus::InvalidArgument);
    // The refinement radius: 9 is refused; 0 gives the network's own positions, as the Rust
    // API's unrefined options do.
    o.threshold = 0.0;
    o.refine_radius = 9;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t4), MatchgsStatus::InvalidArgument);
    o.refine_radius = 0;
    let mut t5 = 0;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t5), MatchgsStatus::Ok);
    let model = matchgs_core::Model::from_weights(&matchgs_weights::WeightsFile::parse(&s.weights).unwrap()).unwrap();
    let opts = matchgs_core::MatchOptions {
        threshold: 0.0,
        ..matchgs_core::MatchOptions::from_config(model.config(), matchgs_core::MatchMode::Full).unrefined()
    };
    let mut raw = vec![matchgs_core::Match { x0: 0., y0: 0., x1: 0., y1: 0., confidence: 0., i: 0, j: 0 }; 4096];
    let n = model.match_pair(&g(&s.img[0]), &g(&s.img[1]), &opts, &mut ws, &mut raw).unwrap().written;
    assert_eq!(t5, n);
    for (c, r) in out.iter().zip(&raw).take(n) {
        assert_eq!((c.x0, c.y0, c.x1, c.y1, c.i, c.j), (r.x0, r.y0, r.x1, r.y1, r.i, r.j));
    }
    // The dense fine stage gives the same matches; 2 is refused.
    o.fine_dense = 2;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut out, &mut t5), MatchgsStatus::InvalidArgument);
    o.fine_dense = 1;
    let mut dense = out.clone();
    let mut t6 = 0;
    assert_eq!(run(&m, &a, &b, &o, &mut ws, &mut dense, &mut t6), MatchgsStatus::Ok);
    assert_eq!((t6, &dense[..n]), (t5, &out[..n]));
}

#[test]
fn rejects_bad_weights_handles_and_pointers() {
    let s = setup();
    let mut m = MatchgsModel::default();
    // Null and truncated weights.
    assert_eq!(unsafe { matchgs_open(null(), 10, 0, &mut m) }, MatchgsStatus::NullPointer);
    assert_eq!(unsafe { matchgs_open(s.weights.as_ptr(), s.weights.len(), 0, null_mut()) }, MatchgsStatus::NullPointer);
    assert_eq!(unsafe { matchgs_open(s.weights.as_ptr(), 100, 0, &mut m) }, MatchgsStatus::InvalidWeights);
    assert_eq!(unsafe { matchgs_open(s.weights.as_ptr(), usize::MAX, 0, &mut m) }, MatchgsStatus::InvalidArgument);
    // Misaligned weights.
    let shifted = AlignedVec::from_bytes(&[&[0u8][..], &s.weights[..]].concat());
    assert_eq!(unsafe { matchgs_open(shifted.as_ptr().add(1), s.weights.len(), 0, &mut m) }, MatchgsStatus::Misaligned);
    // A corrupted tensor is caught only with verification.
    let mut bad = s.weights.to_vec();
    let n = bad.len();
    bad[n - 100] ^= 0x40;
    let bad = AlignedVec::from_bytes(&bad);
    let st = unsafe { matchgs_open(bad.as_ptr(), bad.len(), 1, &mut m) };
    assert!(matches!(st, MatchgsStatus::ChecksumMismatch | MatchgsStatus::InvalidWeights), "{st:?}");
    // A not-opened handle.
    let (a, b) = (image(&s.img[0]), image(&s.img[1]));
    let unopened = MatchgsModel::default();
    let mut ws = vec![0u8; 1 << 20];
    let mut out = vec![MatchgsMatch::default(); 16];
    let mut total = 0;
    assert_eq!(run(&unopened, &a, &b, null(), &mut ws, &mut out, &mut total), MatchgsStatus::InvalidModel);
    assert_eq!(run(null(), &a, &b, null(), &mut ws, &mut out, &mut total), MatchgsStatus::NullPointer);
    let mut n = 0;
    assert_eq!(unsafe { matchgs_workspace_size(&unopened, 64, 64, 64, 64, &mut n) }, MatchgsStatus::InvalidModel);
    let opened = open(&s);
    assert_eq!(unsafe { matchgs_workspace_size(&opened, 64, 64, 64, 64, null_mut()) }, MatchgsStatus::NullPointer);
    assert_eq!(unsafe { matchgs_workspace_size(&opened, 40, 64, 64, 64, &mut n) }, MatchgsStatus::BadImageSize);
    // Null images, null pixel data, null workspace, null output with capacity.
    assert_eq!(run(&opened, null(), &b, null(), &mut ws, &mut out, &mut total), MatchgsStatus::NullPointer);
    let no_data = MatchgsImage { data: null(), ..a };
    assert_eq!(run(&opened, &no_data, &b, null(), &mut ws, &mut out, &mut total), MatchgsStatus::NullPointer);
    let st = unsafe { matchgs_match(&opened, &a, &b, null(), null_mut(), 0, out.as_mut_ptr(), 16, &mut total) };
    assert_eq!(st, MatchgsStatus::NullPointer);
    let st = unsafe { matchgs_match(&opened, &a, &b, null(), ws.as_mut_ptr(), ws.len(), null_mut(), 16, &mut total) };
    assert_eq!(st, MatchgsStatus::NullPointer);
    // Misaligned output array.
    let mut raw = vec![0u32; 64];
    let mis = unsafe { (raw.as_mut_ptr() as *mut u8).add(1) } as *mut MatchgsMatch;
    let st = unsafe { matchgs_match(&opened, &a, &b, null(), ws.as_mut_ptr(), ws.len(), mis, 4, &mut total) };
    assert_eq!(st, MatchgsStatus::Misaligned);
    // Absurd capacity.
    let st = unsafe {
        matchgs_match(&opened, &a, &b, null(), ws.as_mut_ptr(), ws.len(), out.as_mut_ptr(), usize::MAX, &mut total)
    };
    assert_eq!(st, MatchgsStatus::InvalidArgument);
}

#[test]
fn rejects_bad_sizes_strides_and_workspaces_without_touching_outputs() {
    let s = setup();
    let m = open(&s);
    let (a, b) = (image(&s.img[0]), image(&s.img[1]));
    let need = ws_len(&m, &a, &b);
    let mut ws = vec![0u8; need];
    let mut out = vec![MatchgsMatch::default(); 8];
    let mut total = 12345;
    for (img, want) in [
        (MatchgsImage { width: 16, ..a }, MatchgsStatus::BadImageSize),
        (MatchgsImage { width: 0, ..a }, MatchgsStatus::BadImageSize),
        (MatchgsImage { width: a.width - 8, stride: a.width, ..a }, MatchgsStatus::BadImageSize),
        (MatchgsImage { stride: a.width - 1, ..a }, MatchgsStatus::InvalidArgument),
        // An extent beyond the address space is refused before any pointer is formed.
        (MatchgsImage { stride: u32::MAX, height: u32::MAX, ..a }, MatchgsStatus::InvalidArgument),
    ] {
        let st = run(&m, &img, &b, null(), &mut ws, &mut out, &mut total);
        assert_eq!(st, want, "{img:?}");
    }
    // Too small a workspace.
    let st = run(&m, &a, &b, null(), &mut ws[..need - 1], &mut out, &mut total);
    assert_eq!(st, MatchgsStatus::WorkspaceTooSmall);
    assert_eq!(total, 12345, "errors leave the outputs alone");
    assert!(out.iter().all(|o| *o == MatchgsMatch::default()));
    // A stride wider than the width on a padded copy gives the same matches.
    let pad = 7usize;
    let (w, h) = (a.width as usize, a.height as usize);
    let mut padded = vec![0u8; (w + pad) * h];
    for y in 0..h {
        padded[y * (w + pad)..y * (w + pad) + w].copy_from_slice(&s.img[0].2[y * w..(y + 1) * w]);
    }
    let ap = MatchgsImage { data: padded.as_ptr(), stride: (w + pad) as u32, ..a };
    let mut o1 = vec![MatchgsMatch::default(); 4096];
    let mut o2 = vec![MatchgsMatch::default(); 4096];
    let (mut t1, mut t2) = (0, 0);
    assert_eq!(run(&m, &a, &b, null(), &mut ws, &mut o1, &mut t1), MatchgsStatus::Ok);
    assert_eq!(run(&m, &ap, &b, null(), &mut ws, &mut o2, &mut t2), MatchgsStatus::Ok);
    assert_eq!((t1, &o1[..t1]), (t2, &o2[..t2]));
}

/// A C-style executor on two OS threads: each claims task indices from a shared counter.
unsafe extern "C" fn run_on_threads(
    context: *mut std::ffi::c_void,
    n: usize,
    task: unsafe extern "C" fn(*mut std::ffi::c_void, usize),
    task_context: *mut std::ffi::c_void,
) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    // `context` counts the regions run, to check the executor was used.
    let regions = unsafe { &*(context as *const AtomicUsize) };
    regions.fetch_add(1, Ordering::Relaxed);
    struct Ctx(*mut std::ffi::c_void);
    // SAFETY (test): the task context is shared by design (the tasks are Sync).
    unsafe impl Sync for Ctx {}
    impl Ctx {
        fn get(&self) -> *mut std::ffi::c_void {
            self.0
        }
    }
    let (ctx, next) = (Ctx(task_context), AtomicUsize::new(0));
    let work = || loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        if i >= n {
            break;
        }
        unsafe { task(ctx.get(), i) };
    };
    std::thread::scope(|s| {
        s.spawn(work);
        work();
    });
}

#[test]
fn a_c_executor_gives_the_same_matches() {
    let s = setup();
    let m = open(&s);
    let (a, b) = (image(&s.img[0]), image(&s.img[1]));
    let mut ws = vec![0u8; ws_len(&m, &a, &b)];
    let mut want = vec![MatchgsMatch::default(); 512];
    let mut total = 0usize;
    assert_eq!(run(&m, &a, &b, null(), &mut ws, &mut want, &mut total), MatchgsStatus::Ok);
    assert!(total > 10);

    let regions = std::sync::atomic::AtomicUsize::new(0);
    let exec =
        MatchgsExecutor { tasks: 3, context: &regions as *const _ as *mut std::ffi::c_void, run: Some(run_on_threads) };
    let mut n = 0usize;
    let st = unsafe { matchgs_workspace_size_parallel(&m, a.width, a.height, b.width, b.height, 3, &mut n) };
    assert_eq!(st, MatchgsStatus::Ok);
    assert!(n > ws.len(), "three tasks need more scratch than one");
    let call = |ws: &mut [u8], out: &mut [MatchgsMatch], total: &mut usize| unsafe {
        matchgs_match_parallel(&m, &a, &b, null(), ws.as_mut_ptr(), ws.len(), out.as_mut_ptr(), out.len(), total, &exec)
    };
    // One byte short of the three-task size is refused.
    let mut short = vec![0u8; n - 1];
    let mut got = vec![MatchgsMatch::default(); 512];
    let mut t2 = 0usize;
    assert_eq!(call(&mut short, &mut got, &mut t2), MatchgsStatus::WorkspaceTooSmall);
    let mut ws3 = vec![0u8; n];
    assert_eq!(call(&mut ws3, &mut got, &mut t2), MatchgsStatus::Ok);
    assert!(regions.load(std::sync::atomic::Ordering::Relaxed) > 10, "the executor was not used");
    assert_eq!(t2, total);
    let bits = |v: &[MatchgsMatch]| {
        v.iter().map(|m| [m.x0, m.y0, m.x1, m.y1, m.confidence].map(f32::to_bits)).collect::<Vec<_>>()
    };
    assert_eq!(bits(&got[..total]), bits(&want[..total]));
    // A null executor (or a null `run`) is the calling thread alone.
    let mut t3 = 0usize;
    let st = unsafe {
        matchgs_match_parallel(
            &m,
            &a,
            &b,
            null(),
            ws.as_mut_ptr(),
            ws.len(),
            got.as_mut_ptr(),
            got.len(),
            &mut t3,
            null(),
        )
    };
    assert_eq!((st, t3), (MatchgsStatus::Ok, total));
}

#[test]
fn streams_give_the_pairwise_matches_and_refuse_misuse() {
    let s = setup();
    let m = open(&s);
    let (a, b) = (image(&s.img[0]), image(&s.img[1]));
    let shape = MatchgsStreamShape { width: a.width, height: a.height, slots: 2, tasks: 1 };
    let mut len = 0;
    assert_eq!(unsafe { matchgs_stream_workspace_size(&m, shape, &mut len) }, MatchgsStatus::Ok);
    assert_eq!(unsafe { matchgs_stream_workspace_size(&m, shape, null_mut()) }, MatchgsStatus::NullPointer);
    let bad = MatchgsStreamShape { slots: 0, ..shape };
    assert_eq!(unsafe { matchgs_stream_workspace_size(&m, bad, &mut 0) }, MatchgsStatus::InvalidArgument);
    let mut ws = vec![0u8; len];
    // Not made yet, then made; too short.
    assert_eq!(
        unsafe { matchgs_stream_put(&m, shape, ws.as_mut_ptr(), len, 0, &a, null()) },
        MatchgsStatus::InvalidArgument
    );
    assert_eq!(unsafe { matchgs_stream_init(&m, shape, ws.as_mut_ptr(), len - 1) }, MatchgsStatus::WorkspaceTooSmall);
    assert_eq!(unsafe { matchgs_stream_init(&m, shape, ws.as_mut_ptr(), len) }, MatchgsStatus::Ok);
    assert_eq!(unsafe { matchgs_stream_put(&m, shape, ws.as_mut_ptr(), len, 0, &a, null()) }, MatchgsStatus::Ok);
    assert_eq!(
        unsafe { matchgs_stream_put(&m, shape, ws.as_mut_ptr(), len, 2, &b, null()) },
        MatchgsStatus::InvalidArgument
    );
    let mut out = vec![MatchgsMatch::default(); 4096];
    let mut total = 0;
    let st = |ws: &mut [u8], out: &mut [MatchgsMatch], total: &mut usize, s0: u32, s1: u32| unsafe {
        matchgs_stream_match(
            &m,
            shape,
            ws.as_mut_ptr(),
            ws.len(),
            s0,
            s1,
            null(),
            out.as_mut_ptr(),
            out.len(),
            total,
            null(),
        )
    };
    // Slot 1 holds nothing yet.
    assert_eq!(st(&mut ws, &mut out, &mut total, 0, 1), MatchgsStatus::InvalidArgument);
    assert_eq!(unsafe { matchgs_stream_put(&m, shape, ws.as_mut_ptr(), len, 1, &b, null()) }, MatchgsStatus::Ok);
    assert_eq!(st(&mut ws, &mut out, &mut total, 0, 1), MatchgsStatus::Ok);
    let mut pws = vec![0u8; ws_len(&m, &a, &b)];
    let mut want = vec![MatchgsMatch::default(); 4096];
    let mut want_total = 0;
    assert_eq!(run(&m, &a, &b, null(), &mut pws, &mut want, &mut want_total), MatchgsStatus::Ok);
    assert!(want_total > 0);
    assert_eq!(total, want_total);
    assert_eq!(&out[..total.min(4096)], &want[..want_total.min(4096)]);
    // Another shape over the same workspace is refused; null pointers are reported.
    let other = MatchgsStreamShape { slots: 1, ..shape };
    assert_eq!(
        unsafe { matchgs_stream_put(&m, other, ws.as_mut_ptr(), len, 0, &a, null()) },
        MatchgsStatus::InvalidArgument
    );
    assert_eq!(unsafe { matchgs_stream_put(&m, shape, null_mut(), len, 0, &a, null()) }, MatchgsStatus::NullPointer);
    assert_eq!(
        unsafe { matchgs_stream_put(&m, shape, ws.as_mut_ptr(), len, 0, null(), null()) },
        MatchgsStatus::NullPointer
    );
    assert_eq!(unsafe { matchgs_stream_init(null(), shape, ws.as_mut_ptr(), len) }, MatchgsStatus::NullPointer);
}
