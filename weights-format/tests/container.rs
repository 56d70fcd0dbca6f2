//! Round trips and one test per rejection. Byte offsets below are the ones FORMAT.md specifies.

use matchgs_convert::quantize;
use matchgs_weights::writer::{reseal, OwnedData, Writer};
use matchgs_weights::{AlignedVec, Error, ModelConfig, TensorData, TensorFault, WeightsFile};

const ENTRY: usize = 64; // first directory entry
const ENTRY_LEN: usize = 160;
const E_DTYPE: usize = 64;
const E_RANK: usize = 66;
const E_DIMS: usize = 72;
const E_DATA_OFFSET: usize = 120;
const E_DATA_LEN: usize = 128;

fn lcg(seed: &mut u64) -> f32 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
}

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n).map(|_| lcg(&mut s) * 3.0).collect()
}

/// Tensors of every rank the model uses: scalar-like [1], vectors, matrices, conv kernels.
fn shapes() -> Vec<(&'static str, Vec<usize>)> {
    vec![
        ("a.lambda", vec![1]),
        ("b.bias", vec![7]),
        ("c.linear", vec![5, 9]),
        ("d.conv3", vec![4, 3, 3, 3]),
        ("e.depthwise", vec![6, 1, 4, 4]),
        ("f.rank3", vec![2, 3, 5]),
    ]
}

/// Each tensor written: name, shape, the f32 values it was made from.
type Written = Vec<(&'static str, Vec<usize>, Vec<f32>)>;

fn build(dtype: &str) -> (Vec<u8>, Written) {
    let mut w = Writer::new(ModelConfig::released_eloftr()).unwrap();
    let mut kept = Vec::new();
    for (i, (name, shape)) in shapes().into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let v = values(n, i as u64 + 1);
        let data = match dtype {
            "f16" => OwnedData::F16(quantize::to_f16(&v)),
            "int8" => {
                let (q, s) = quantize::to_i8_per_channel(&v, shape[0], 127).unwrap();
                OwnedData::I8 { values: q, scales: s }
            }
            _ => OwnedData::F32(v.clone()),
        };
        w.add(name, &shape, data).unwrap();
        kept.push((name, shape, v));
    }
    (w.to_bytes(), kept)
}

fn parse(bytes: &[u8]) -> Result<(), Error> {
    let aligned = AlignedVec::from_bytes(bytes);
    WeightsFile::parse(&aligned).map(|_| ())
}

fn tensor_fault(bytes: &[u8]) -> TensorFault {
    match parse(bytes) {
        Err(Error::Tensor { fault, .. }) => fault,
        other => panic!("expected a tensor fault, got {other:?}"),
    }
}

fn put_u64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}
fn get_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

#[test]
fn f32_round_trip_is_exact() {
    let (bytes, kept) = build("f32");
    let buf = AlignedVec::from_bytes(&bytes);
    let f = WeightsFile::parse(&buf).unwrap();
    f.verify_checksums().unwrap();
    assert_eq!(*f.config(), ModelConfig::released_eloftr());
    assert_eq!(f.tensor_count(), kept.len());
    for (name, shape, v) in &kept {
        let t = f.tensor(name).unwrap();
        assert_eq!(t.shape.dims(), &shape[..]);
        assert_eq!(t.f32().unwrap(), &v[..], "{name}");
        // Zero copy: the slice points into the buffer.
        let p = t.f32().unwrap().as_ptr() as usize;
        assert!(p >= buf.as_ptr() as usize && p < buf.as_ptr() as usize + buf.len());
        assert_eq!(p % 64, 0);
    }
}

#[test]
fn f16_round_trip_is_exact() {
    let (bytes, kept) = build("f16");
    let buf = AlignedVec::from_bytes(&bytes);
    let f = WeightsFile::parse(&buf).unwrap();
    f.verify_checksums().unwrap();
    for (name, _, v) in &kept {
        let got = f.tensor(name).unwrap().f16().unwrap();
        let want = quantize::to_f16(v);
        assert_eq!(
            got.iter().map(|h| h.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|h| h.to_bits()).collect::<Vec<_>>()
        );
        // And f16 rounding itself is within half an f16 ulp.
        for (g, x) in got.iter().zip(v) {
            let rel = (g.to_f32() - x).abs() / x.abs().max(6.1e-5);
            assert!(rel <= 4.9e-4, "{name}: {x} -> {g}");
        }
    }
}

#[test]
fn int8_dequantization_is_within_half_a_step_per_channel() {
    let (bytes, kept) = build("int8");
    let buf = AlignedVec::from_bytes(&bytes);
    let f = WeightsFile::parse(&buf).unwrap();
    f.verify_checksums().unwrap();
    for (name, shape, v) in &kept {
        let t = f.tensor(name).unwrap();
        let TensorData::I8 { values, scales } = t.data else { panic!("{name} not int8") };
        assert_eq!(scales.len(), shape[0]);
        let per = v.len() / shape[0];
        let deq = quantize::dequantize_i8(values, scales);
        for (i, (&d, &x)) in deq.iter().zip(v).enumerate() {
            let step = scales[i / per];
            assert!((d - x).abs() <= 0.5 * step * (1.0 + 1e-6), "{name}[{i}]: {x} -> {d}, step {step}");
        }
        // The largest magnitude of each channel maps to +-127.
        for c in 0..shape[0] {
            assert_eq!(values[c * per..(c + 1) * per].iter().map(|q| q.unsigned_abs()).max(), Some(127));
        }
    }
}

#[test]
fn head_config_and_empty_file_round_trip() {
    let mut cfg = ModelConfig::released_eloftr();
    cfg.head = Some(matchgs_weights::HeadConfig { transformed_dim: 192, hidden_dim: 128, embed_dim: 128, d2: 128 });
    let bytes = Writer::new(cfg).unwrap().to_bytes();
    let buf = AlignedVec::from_bytes(&bytes);
    let f = WeightsFile::parse(&buf).unwrap();
    assert_eq!(*f.config(), cfg);
    assert_eq!(f.tensor_count(), 0);
    assert!(matches!(f.tensor("x"), Err(Error::MissingTensor { .. })));
}

/// A boolean key written only when true: one more 16-byte record, read back; absent reads false;
/// a value other than 0 or 1 is refused by name.
fn flag_is_written_only_when_set(
    key: u32,
    name: &'static str,
    set: fn(&mut ModelConfig),
    get: fn(&ModelConfig) -> bool,
) {
    let upstream = Writer::new(ModelConfig::released_eloftr()).unwrap().to_bytes();
    let mut cfg = ModelConfig::released_eloftr();
    set(&mut cfg);
    let flagged = Writer::new(cfg).unwrap().to_bytes();
    // Files are padded to 64 bytes, so compare the record counts.
    let records = |b: &[u8]| b.windows(4).filter(|w| *w == key.to_le_bytes()).count();
    assert_eq!((records(&upstream), records(&flagged)), (0, 1), "{name}");
    assert_eq!(*WeightsFile::parse(&AlignedVec::from_bytes(&flagged)).unwrap().config(), cfg);
    assert!(!get(WeightsFile::parse(&AlignedVec::from_bytes(&upstream)).unwrap().config()));
    let mut b = flagged.clone();
    let at = b.windows(4).position(|w| w == key.to_le_bytes()).unwrap();
    b[at + 8] = 2;
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::ConfigBadValue { key: name }));
}

#[test]
fn centred_window_is_written_only_when_set() {
    flag_is_written_only_when_set(
        0x8000_0033,
        "fine.centred_window",
        |c| c.fine_centred_window = true,
        |c| c.fine_centred_window,
    );
}

#[test]
fn mutual_pick_is_written_only_when_set() {
    flag_is_written_only_when_set(
        0x8000_0034,
        "fine.mutual_pick",
        |c| c.fine_mutual_pick = true,
        |c| c.fine_mutual_pick,
    );
}

#[test]
fn lookups_report_missing_and_wrong_dtype() {
    let (bytes, _) = build("f32");
    let buf = AlignedVec::from_bytes(&bytes);
    let f = WeightsFile::parse(&buf).unwrap();
    let e = f.tensor("nope").unwrap_err();
    assert_eq!(e.to_string(), "tensor \"nope\" is not in the weights file");
    let e = f.tensor("c.linear").unwrap().f16().unwrap_err();
    assert_eq!(e.to_string(), "tensor \"c.linear\" is f32, expected f16");
}

#[test]
fn rejects_truncated_files() {
    let (bytes, _) = build("f32");
    for cut in [0, 7, 63, 64, 200, bytes.len() / 2, bytes.len() - 1] {
        let e = parse(&bytes[..cut]).unwrap_err();
        assert!(matches!(e, Error::Truncated { .. }), "cut {cut}: {e:?}");
    }
}

#[test]
fn rejects_bad_magic_version_flags_and_length() {
    let (bytes, _) = build("f32");
    let mut b = bytes.clone();
    b[1] = b'X';
    assert_eq!(parse(&b), Err(Error::BadMagic));

    let mut b = bytes.clone();
    b[8] = 2;
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::UnsupportedVersion { major: 2, minor: 0 }));

    let mut b = bytes.clone();
    b[16] = 0x04; // an unknown required flag
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::UnknownRequiredFlags { bits: 4 }));

    // Unknown optional flags are fine.
    let mut b = bytes.clone();
    b[24] |= 0x80;
    reseal(&mut b);
    assert_eq!(parse(&b), Ok(()));

    let mut b = bytes.clone();
    b.extend_from_slice(&[0u8; 64]);
    assert!(matches!(parse(&b), Err(Error::FileLengthMismatch { .. })));
}

#[test]
fn rejects_a_bad_metadata_checksum() {
    let (mut b, _) = build("f32");
    b[ENTRY + 70] ^= 1; // inside an entry's crc field, not resealed
    assert!(matches!(parse(&b), Err(Error::MetadataChecksum { .. })));
}

#[test]
fn rejects_a_bad_tensor_checksum_only_when_verifying() {
    let (mut b, _) = build("f32");
    let off = get_u64(&b, ENTRY + E_DATA_OFFSET) as usize;
    b[off] ^= 0x55;
    let buf = AlignedVec::from_bytes(&b);
    let f = WeightsFile::parse(&buf).unwrap();
    match f.verify_checksums() {
        Err(Error::Tensor { index: 0, fault: TensorFault::DataChecksum { .. }, .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn rejects_misaligned_data() {
    let (mut b, _) = build("f32");
    let e = ENTRY + ENTRY_LEN; // second tensor
    let off = get_u64(&b, e + E_DATA_OFFSET);
    put_u64(&mut b, e + E_DATA_OFFSET, off + 4);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::Misaligned { offset: off + 4 });
}

#[test]
fn rejects_a_misaligned_buffer() {
    let (bytes, _) = build("f32");
    let buf = AlignedVec::from_bytes(&[&[0u8][..], &bytes].concat());
    assert!(matches!(WeightsFile::parse(&buf[1..]), Err(Error::MisalignedBuffer { address_mod_4: 1 })));
}

#[test]
fn rejects_overlapping_tensors() {
    let (mut b, _) = build("f32");
    let first = get_u64(&b, ENTRY + E_DATA_OFFSET);
    put_u64(&mut b, ENTRY + ENTRY_LEN + E_DATA_OFFSET, first);
    reseal(&mut b);
    assert!(matches!(tensor_fault(&b), TensorFault::Overlap { .. }));
}

#[test]
fn rejects_out_of_bounds_tensors() {
    let (mut b, kept) = build("f32");
    let last = ENTRY + (kept.len() - 1) * ENTRY_LEN;
    let len = b.len() as u64;
    put_u64(&mut b, last + E_DATA_OFFSET, len);
    reseal(&mut b);
    assert!(matches!(tensor_fault(&b), TensorFault::OutOfBounds { .. }));
    let (mut b, _) = build("f32");
    put_u64(&mut b, ENTRY + E_DATA_OFFSET, u64::MAX - 63);
    reseal(&mut b);
    assert!(matches!(tensor_fault(&b), TensorFault::ShapeOverflow | TensorFault::OutOfBounds { .. }));
}

#[test]
fn rejects_holes_between_tensors() {
    let (mut b, _) = build("f32");
    let e = ENTRY + 2 * ENTRY_LEN;
    let off = get_u64(&b, e + E_DATA_OFFSET);
    put_u64(&mut b, e + E_DATA_OFFSET, off + 64);
    reseal(&mut b);
    assert!(matches!(tensor_fault(&b), TensorFault::Gap { .. } | TensorFault::OutOfBounds { .. }));
}

#[test]
fn rejects_dimensions_whose_product_overflows() {
    let (mut b, _) = build("f32");
    let e = ENTRY + 2 * ENTRY_LEN; // "c.linear", rank 2
    put_u64(&mut b, e + E_DIMS, 1 << 40);
    put_u64(&mut b, e + E_DIMS + 8, 1 << 40);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::ShapeOverflow);
    // Element count fits but the byte count does not.
    put_u64(&mut b, e + E_DIMS, 1 << 31);
    put_u64(&mut b, e + E_DIMS + 8, 1 << 31);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::ShapeOverflow);
}

#[test]
fn rejects_zero_dims_and_bad_ranks() {
    let (mut b, _) = build("f32");
    put_u64(&mut b, ENTRY + E_DIMS, 0);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::ZeroDim { axis: 0 });
    let (mut b, _) = build("f32");
    b[ENTRY + E_RANK] = 9;
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::RankTooLarge(9));
    let (mut b, _) = build("f32");
    put_u64(&mut b, ENTRY + E_DIMS + 8 * 3, 5); // past rank 1
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::UnusedDimNonZero { axis: 3 });
}

#[test]
fn rejects_a_length_that_does_not_match_dtype_and_shape() {
    let (mut b, _) = build("f32");
    let e = ENTRY + ENTRY_LEN;
    let len = get_u64(&b, e + E_DATA_LEN);
    put_u64(&mut b, e + E_DATA_LEN, len - 4);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::LengthMismatch { expected: len, found: len - 4 });
    // Same bytes re-labelled as f16 no longer match the shape.
    let (mut b, _) = build("f32");
    b[ENTRY + ENTRY_LEN + E_DTYPE] = 2;
    reseal(&mut b);
    assert!(matches!(tensor_fault(&b), TensorFault::LengthMismatch { .. }));
}

#[test]
fn rejects_duplicate_and_unsorted_names() {
    let (mut b, _) = build("f32");
    let (a, c) = (ENTRY, ENTRY + ENTRY_LEN);
    let name: Vec<u8> = b[a..a + 64].to_vec();
    b[c..c + 64].copy_from_slice(&name);
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::DuplicateName);

    let (mut b, _) = build("f32");
    b[c] = b'0'; // "0.bias" sorts before "a.lambda"
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::Unsorted);

    let (mut b, _) = build("f32");
    b[a + 63] = b'x'; // no NUL terminator
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::BadName);
}

#[test]
fn rejects_unknown_dtypes_and_nonzero_padding() {
    let (mut b, _) = build("f32");
    b[ENTRY + E_DTYPE] = 42;
    reseal(&mut b);
    assert_eq!(tensor_fault(&b), TensorFault::UnknownDtype(42));

    let (mut b, _) = build("f32");
    // "a.lambda" is 4 bytes: the next 60 bytes are padding.
    let off = get_u64(&b, ENTRY + E_DATA_OFFSET) as usize;
    b[off + 10] = 1;
    assert!(matches!(tensor_fault(&b), TensorFault::NonZeroPadding { .. }));
}

#[test]
fn rejects_bad_int8_scales() {
    let (mut b, _) = build("int8");
    let e = ENTRY + 2 * ENTRY_LEN; // c.linear
    let scales_at = get_u64(&b, e + 136) as usize;
    b[scales_at..scales_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    // Scales are data, not metadata: no reseal needed.
    assert_eq!(tensor_fault(&b), TensorFault::BadScale { channel: 0 });
}

#[test]
fn rejects_bad_config_sections() {
    let (bytes, kept) = build("f32");
    let cfg_at = 64 + kept.len() * ENTRY_LEN;
    let n = u32::from_le_bytes(bytes[44..48].try_into().unwrap()) as usize;
    // Records are sorted; find the d_model record (key 0x80000020).
    let find = |b: &[u8], key: u32| {
        (0..n)
            .map(|i| cfg_at + 16 * i)
            .find(|&at| u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) == key)
            .unwrap()
    };
    let mut b = bytes.clone();
    let at = find(&b, 0x8000_0020);
    b[at + 8] = 100; // d_model 100 != width 256
    reseal(&mut b);
    assert!(matches!(parse(&b), Err(Error::InvalidConfig { .. })));

    let mut b = bytes.clone();
    let at = find(&b, 0x8000_0021);
    b[at..at + 4].copy_from_slice(&0x8000_0010u32.to_le_bytes()); // a known key, out of order
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::ConfigUnsorted { index: (at - cfg_at) as u32 / 16 }));

    let mut b = bytes.clone();
    let last = cfg_at + 16 * (n - 1);
    b[last..last + 4].copy_from_slice(&0x8fff_ffffu32.to_le_bytes());
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::ConfigUnknownRequiredKey { key: 0x8fff_ffff }));

    // An unknown optional key is skipped: replace match.opt_threshold (0x43, the first record)
    // with 0x44; the reader then falls back to the default opt threshold.
    let mut b = bytes.clone();
    assert_eq!(u32::from_le_bytes(b[cfg_at..cfg_at + 4].try_into().unwrap()), 0x43);
    b[cfg_at..cfg_at + 4].copy_from_slice(&0x44u32.to_le_bytes());
    reseal(&mut b);
    assert_eq!(parse(&b), Ok(()));

    // A required key missing: shift every record up by one, dropping the last (head.present),
    // and put an unknown optional key (0x01, sorts first) in the freed first slot.
    let mut b = bytes.clone();
    b.copy_within(cfg_at..last, cfg_at + 16);
    b[cfg_at..cfg_at + 16].copy_from_slice(&[1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::ConfigMissingKey { key: "head.present" }));

    let mut b = bytes.clone();
    let at = find(&b, 0x8000_0021);
    let prev = b[at - 16..at].to_vec();
    b[at..at + 16].copy_from_slice(&prev); // duplicate record
    reseal(&mut b);
    assert!(matches!(parse(&b), Err(Error::ConfigDuplicateKey { .. })));

    let mut b = bytes.clone();
    let at = find(&b, 0x8000_0040); // dsmax temperature, f32
    b[at + 8..at + 12].copy_from_slice(&f32::INFINITY.to_bits().to_le_bytes());
    reseal(&mut b);
    assert_eq!(parse(&b), Err(Error::ConfigBadValue { key: "match.dsmax_temperature" }));
}

#[test]
fn mutated_files_never_panic() {
    let (bytes, _) = build("int8");
    let mut seed = 7u64;
    let mut rejected = 0;
    for _ in 0..20_000 {
        let mut b = bytes.clone();
        for _ in 0..1 + (lcg(&mut seed).abs() * 4.0) as usize {
            let at = ((lcg(&mut seed).abs() * b.len() as f32) as usize).min(b.len() - 1);
            b[at] = (lcg(&mut seed) * 255.0) as i32 as u8;
        }
        if lcg(&mut seed) > 0.5 {
            reseal(&mut b);
        }
        let buf = AlignedVec::from_bytes(&b);
        match WeightsFile::parse(&buf) {
            Ok(f) => {
                let _ = f.verify_checksums();
                for t in f.tensors() {
                    let _ = t.map(|t| t.byte_len());
                }
            }
            Err(e) => {
                rejected += 1;
                assert!(!e.to_string().is_empty());
            }
        }
    }
    assert!(rejected > 1000, "mutations should mostly be caught, got {rejected}");
}

/// The fuzz seed corpus is a set of valid files of every dtype; this keeps it parseable as the
/// format evolves. `MATCHGS_WRITE_SEEDS=1 cargo test -p matchgs-weights fuzz_seeds` rewrites it.
#[test]
fn fuzz_seeds_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/weights_reader");
    if std::env::var_os("MATCHGS_WRITE_SEEDS").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        for dtype in ["f32", "f16", "int8"] {
            std::fs::write(dir.join(format!("seed-{dtype}.mgw")), build(dtype).0).unwrap();
        }
        let empty = Writer::new(ModelConfig::released_eloftr()).unwrap().to_bytes();
        std::fs::write(dir.join("seed-empty.mgw"), empty).unwrap();
    }
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap().to_string_lossy().starts_with("seed-") {
            let b = std::fs::read(&path).unwrap();
            parse(&b).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 4, "seed corpus missing in {}", dir.display());
}

/// A LoFTR config round-trips; its file holds none of the EfficientLoFTR-only keys, and an
/// EfficientLoFTR file none of the LoFTR ones (so files written before LoFTR are unchanged).
#[test]
fn loftr_config_round_trips_without_the_other_architectures_keys() {
    let mut cfg = ModelConfig::released_loftr();
    cfg.loftr.pe_temp_bug_fix = true;
    let bytes = Writer::new(cfg).unwrap().to_bytes();
    let buf = AlignedVec::from_bytes(&bytes);
    assert_eq!(*WeightsFile::parse(&buf).unwrap().config(), cfg);
    let has = |b: &[u8], key: u32| b.windows(4).any(|w| w == key.to_le_bytes());
    for key in [0x8000_0024u32, 0x8000_0027, 0x8000_0031, 0x8000_0032, 0x0000_0043] {
        assert!(!has(&bytes, key), "{key:#x} in a LoFTR file");
    }
    let e = Writer::new(ModelConfig::released_eloftr()).unwrap().to_bytes();
    for key in [0x8000_0044u32, 0x8000_0070, 0x8000_0071, 0x8000_0072, 0x8000_0073, 0x8000_0074] {
        assert!(!has(&e, key), "{key:#x} in an EfficientLoFTR file");
        assert!(has(&bytes, key), "{key:#x} missing from a LoFTR file");
    }
    // LoFTR-specific relations are checked.
    let mut bad = ModelConfig::released_loftr();
    bad.fine_window = 4;
    assert!(Writer::new(bad).is_err());
    let mut bad = ModelConfig::released_loftr();
    bad.backbone_widths[0] = 64;
    assert!(Writer::new(bad).is_err());
}
