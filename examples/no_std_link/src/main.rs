//! A `#![no_std]`, `#![no_main]` program: the matcher, the weights reader and the C-ABI layer,
//! with no allocator and its own panic handler, matching an embedded image pair with an embedded
//! model. The only thing it takes from the host is the C runtime's entry into `main` and two
//! libc calls to print and exit (plus the `mem*` functions the compiler emits); firmware would
//! supply its own.
//!
//! Build and run (from the repository root):
//! `cargo run --release --manifest-path examples/no_std_link/Cargo.toml`
#![no_std]
#![no_main]

use core::ffi::c_int;
use core::ptr::addr_of_mut;

use matchgs::capi::{
    matchgs_match, matchgs_open, matchgs_workspace_size, MatchgsImage, MatchgsMatch, MatchgsModel, MatchgsStatus,
};

static MODEL: &[u8] = matchgs_weights::include_weights!("../../data/small_random.mgw");
static IMAGE0: &[u8] = include_bytes!("../../data/pair_a.pgm");
static IMAGE1: &[u8] = include_bytes!("../../data/pair_b.pgm");

/// Scratch memory for the pair, reserved at link time (the binary's .bss).
const WORKSPACE_LEN: usize = 16 << 20;
static mut WORKSPACE: [u8; WORKSPACE_LEN] = [0; WORKSPACE_LEN];
static mut MATCHES: [MatchgsMatch; 2048] =
    [MatchgsMatch { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 2048];

// The host C library: its start-up code calls `main`; `write` and `_exit` do the I/O.
#[link(name = "c")]
extern "C" {
    fn write(fd: c_int, buf: *const u8, count: usize) -> isize;
    fn _exit(status: c_int) -> !;
}

fn print(bytes: &[u8]) {
    // SAFETY: `bytes` is a valid readable buffer of `bytes.len()` bytes for the call's duration.
    unsafe { write(1, bytes.as_ptr(), bytes.len()) };
}

fn print_usize(mut v: usize) {
    let mut digits = [0u8; 20];
    let mut n = 0;
    loop {
        digits[19 - n] = b'0' + (v % 10) as u8;
        n += 1;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    print(&digits[20 - n..]);
}

fn exit(code: c_int) -> ! {
    // SAFETY: `_exit` takes any status and never returns.
    unsafe { _exit(code) }
}

/// Parses a binary PGM header: returns (width, height, pixel offset).
fn pgm(bytes: &[u8]) -> Option<(u32, u32, usize)> {
    let mut fields = [0u32; 3];
    let mut at = 2;
    if bytes.get(..2)? != b"P5" {
        return None;
    }
    for f in fields.iter_mut() {
        while bytes.get(at)?.is_ascii_whitespace() {
            at += 1;
        }
        while let Some(d) = bytes.get(at).filter(|c| c.is_ascii_digit()) {
            *f = f.checked_mul(10)?.checked_add((d - b'0') as u32)?;
            at += 1;
        }
    }
    (fields[2] == 255).then_some((fields[0], fields[1], at + 1))
}

fn image(bytes: &'static [u8]) -> MatchgsImage {
    let Some((width, height, offset)) = pgm(bytes) else {
        print(b"bad embedded image\n");
        exit(2)
    };
    MatchgsImage { data: bytes[offset..].as_ptr(), width, height, stride: width }
}

fn check(what: &[u8], s: MatchgsStatus) {
    if s != MatchgsStatus::Ok {
        print(what);
        print(b" failed\n");
        exit(1);
    }
}

#[no_mangle]
pub extern "C" fn main(_argc: c_int, _argv: *const *const u8) -> c_int {
    let (img0, img1) = (image(IMAGE0), image(IMAGE1));
    let mut model = MatchgsModel::default();
    // SAFETY: MODEL is a static, aligned, readable buffer; `model` is a valid out-pointer.
    check(b"open", unsafe { matchgs_open(MODEL.as_ptr(), MODEL.len(), 1, &mut model) });
    let mut needed = 0usize;
    // SAFETY: `model` was filled by matchgs_open; `needed` is a valid out-pointer.
    check(b"workspace size", unsafe {
        matchgs_workspace_size(&model, img0.width, img0.height, img1.width, img1.height, &mut needed)
    });
    if needed > WORKSPACE_LEN {
        print(b"embedded workspace too small\n");
        exit(1);
    }
    let mut total = 0usize;
    // SAFETY: single-threaded program: nothing else touches WORKSPACE or MATCHES; the image
    // pointers cover their pixel data; the statics outlive the call.
    let status = unsafe {
        matchgs_match(
            &model,
            &img0,
            &img1,
            core::ptr::null(),
            addr_of_mut!(WORKSPACE).cast::<u8>(),
            WORKSPACE_LEN,
            addr_of_mut!(MATCHES).cast::<MatchgsMatch>(),
            2048,
            &mut total,
        )
    };
    check(b"match", status);
    print(b"no_std match: ");
    print_usize(total);
    print(b" matches, workspace ");
    print_usize(needed);
    print(b" bytes\n");
    0
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    print(b"panic\n");
    exit(101)
}
