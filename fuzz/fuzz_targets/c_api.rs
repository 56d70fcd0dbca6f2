//! The C ABI with arbitrary sizes, strides, capacities, workspace lengths and options over a
//! fuzzer-owned pixel buffer: every call returns a status, never crashes, never reads or writes
//! outside the buffers it was given (ASan watches), and never writes outputs on error.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs::capi::*;

static MODEL: &[u8] = matchgs_weights::include_weights!("../../examples/data/small_random.mgw");

fn u32_at(d: &[u8], at: usize) -> u32 {
    d.get(at..at + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).unwrap_or(0)
}

/// A C-style executor that runs the tasks last to first on the calling thread.
unsafe extern "C" fn run_reversed(
    _context: *mut core::ffi::c_void,
    n: usize,
    task: unsafe extern "C" fn(*mut core::ffi::c_void, usize),
    task_context: *mut core::ffi::c_void,
) {
    for i in (0..n).rev() {
        // SAFETY: the library's task with its own context, each index once.
        unsafe { task(task_context, i) };
    }
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 32 {
        return;
    }
    let mut model = MatchgsModel::default();
    // SAFETY: MODEL is a static aligned buffer; `model` is a valid out-pointer.
    if unsafe { matchgs_open(MODEL.as_ptr(), MODEL.len(), 0, &mut model) } != MatchgsStatus::Ok {
        panic!("the bundled model must open");
    }
    // Header: sizes kept small so a run stays fast (inference is real), but strides, workspace
    // and capacity take any value up to what the buffers really hold.
    let dims = |v: u32| (v % 100) + 1; // 1..=100, mostly not multiples of 32
    let (w0, h0) = (dims(u32_at(data, 0)), dims(u32_at(data, 4)));
    let (w1, h1) = (dims(u32_at(data, 8)), dims(u32_at(data, 12)));
    let (s0, s1) = (w0 + u32_at(data, 16) % 8, w1 + u32_at(data, 20) % 8);
    let capacity = (u32_at(data, 24) % 64) as usize;
    let opts = MatchgsOptions {
        mode: data[28] as u32 % 3,
        threshold: (data[29] as f32 - 20.0) / 10.0,
        border: data[30] as u32 % 5,
        // 0 (off), 1..=8, and the refused 9.
        refine_radius: (data[30] as u32 / 5) % 10,
        // 0 (sparse), 1 (dense), and the refused 2.
        fine_dense: (data[29] as u32 / 7) % 3,
    };
    let ws_frac = data[31];
    // 1 task: `matchgs_match`; 2..=4: `matchgs_match_parallel` with a reversed-order executor.
    let tasks = 1 + (data[30] as usize / 5) % 4;
    let exec = MatchgsExecutor { tasks, context: core::ptr::null_mut(), run: Some(run_reversed) };
    let pixels = &data[32..];
    // Each image's buffer is exactly what its stride and height claim, taken from the input.
    let need = |w: u32, h: u32, s: u32| (s as usize) * (h as usize - 1) + w as usize;
    let (n0, n1) = (need(w0, h0, s0), need(w1, h1, s1));
    let mut buf0 = vec![0u8; n0];
    let mut buf1 = vec![0u8; n1];
    for (k, b) in buf0.iter_mut().chain(buf1.iter_mut()).enumerate() {
        *b = pixels.get(k % pixels.len().max(1)).copied().unwrap_or(0);
    }
    let img0 = MatchgsImage { data: buf0.as_ptr(), width: w0, height: h0, stride: s0 };
    let img1 = MatchgsImage { data: buf1.as_ptr(), width: w1, height: h1, stride: s1 };
    let mut needed = 0usize;
    // SAFETY: valid handle and out-pointer.
    let sized = unsafe { matchgs_workspace_size_parallel(&model, w0, h0, w1, h1, tasks, &mut needed) };
    let ws_len = if sized == MatchgsStatus::Ok { needed * ws_frac as usize / 200 } else { 4096 };
    let mut ws = vec![0u8; ws_len.max(1)];
    let mut out = vec![MatchgsMatch::default(); capacity];
    let mut total = usize::MAX;
    // SAFETY: every pointer covers exactly the length passed with it.
    let (wp, wl, op) = (ws.as_mut_ptr(), ws_len.max(1).min(ws.len()), out.as_mut_ptr());
    let st = unsafe {
        if tasks == 1 {
            matchgs_match(&model, &img0, &img1, &opts, wp, wl, op, capacity, &mut total)
        } else {
            matchgs_match_parallel(&model, &img0, &img1, &opts, wp, wl, op, capacity, &mut total, &exec)
        }
    };
    if st == MatchgsStatus::Ok {
        assert!(sized == MatchgsStatus::Ok && ws_len >= needed);
        assert!(total != usize::MAX);
        for m in out.iter().take(total.min(capacity)) {
            assert!(m.x0.is_finite() && m.y0.is_finite() && m.x1.is_finite() && m.y1.is_finite());
        }
    } else {
        assert_eq!(total, usize::MAX, "no output on error");
    }
    // The stream calls with the same inputs: a shape from the first image (slots 0..=3, one of
    // them refused), both images put into slots the input picks, then matched.
    let shape = MatchgsStreamShape { width: w0, height: h0, slots: u32::from(data[31] % 4), tasks: tasks as u32 };
    let mut sneed = 0usize;
    // SAFETY: valid handle and out-pointer.
    let ssized = unsafe { matchgs_stream_workspace_size(&model, shape, &mut sneed) };
    let slen = if ssized == MatchgsStatus::Ok { sneed * ws_frac as usize / 200 } else { 4096 };
    let mut sws = vec![0u8; slen.max(1)];
    let (sp, sl) = (sws.as_mut_ptr(), slen.max(1).min(sws.len()));
    let slot = |k: usize| u32::from(data[(24 + k) % 32] % 4);
    // SAFETY: every pointer covers exactly the length passed with it.
    unsafe {
        let init = matchgs_stream_init(&model, shape, sp, sl);
        let p0 = matchgs_stream_put(&model, shape, sp, sl, slot(0), &img0, &exec);
        let p1 = matchgs_stream_put(&model, shape, sp, sl, slot(1), &img1, &exec);
        let mut stotal = usize::MAX;
        let sm = matchgs_stream_match(&model, shape, sp, sl, slot(2), slot(3), &opts, op, capacity, &mut stotal, &exec);
        if sm == MatchgsStatus::Ok {
            assert!(init == MatchgsStatus::Ok && (p0 == MatchgsStatus::Ok || p1 == MatchgsStatus::Ok));
            assert!(stotal != usize::MAX);
        } else {
            assert_eq!(stotal, usize::MAX, "no output on error");
        }
    }
});
