//! A seeded corpus of mutated, truncated and oversized model files, generated here.

use std::collections::{BTreeMap, HashMap};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::process::Command;

use safetensors::Dtype;
use srpo_model_format::import::{ImportOptions, model_from_state_dict, read_state_dict};
use srpo_model_format::schema::keys;
use srpo_model_format::{Limits, ModelFile, ModelInfo, ParseError};
use srpo_tests::procs::cargo_bin;
use srpo_tests::{
    RawTensor, Rng, explode, hopper_dir, raw_safetensors, raw_safetensors_opt, tiny_full_model,
};

type Check = Box<dyn Fn(&ParseError) -> bool>;

struct Case {
    label: String,
    bytes: Vec<u8>,
    limits: Limits,
    check: Check,
}

fn any() -> Check {
    Box::new(|_| true)
}

fn case(label: impl Into<String>, bytes: Vec<u8>, check: Check) -> Case {
    Case {
        label: label.into(),
        bytes,
        limits: Limits::default(),
        check,
    }
}

fn hopper_model_bytes() -> Vec<u8> {
    let path = hopper_dir().join("policy_hopper_seed0.pth");
    let sd = read_state_dict(&path).unwrap_or_else(|e| panic!("{e}"));
    let opts = ImportOptions {
        info: ModelInfo {
            model_version: 1,
            dataset: Some("hopper fixture".into()),
            ..ModelInfo::default()
        },
        ..ImportOptions::default()
    };
    let m = model_from_state_dict(&path, sd, &opts).unwrap_or_else(|e| panic!("{e}"));
    m.to_bytes().unwrap_or_else(|e| panic!("{e}"))
}

fn header_len(bytes: &[u8]) -> usize {
    let mut p = [0u8; 8];
    p.copy_from_slice(&bytes[..8]);
    u64::from_le_bytes(p) as usize
}

fn set_meta(meta: &HashMap<String, String>, key: &str, value: &str) -> HashMap<String, String> {
    let mut m = meta.clone();
    m.insert(key.to_string(), value.to_string());
    m
}

fn without_sha(meta: &HashMap<String, String>) -> HashMap<String, String> {
    let mut m = meta.clone();
    m.remove(keys::SHA256);
    m
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Every mutation family, for one valid base file.
fn mutations(name: &str, base: &[u8], rng: &mut Rng, every_truncation: bool) -> Vec<Case> {
    let mut out = Vec::new();
    let (tensors, meta) = explode(base);
    let hl = header_len(base);
    let data_start = 8 + hl;

    // truncations: every length, or every structural boundary and its neighbours
    let cuts: Vec<usize> = if every_truncation {
        (0..base.len()).collect()
    } else {
        let mut c: Vec<usize> = (0..=16).collect();
        c.extend([data_start - 2, data_start - 1, data_start, data_start + 1]);
        let mut off = data_start;
        for (_, _, _, b) in &tensors {
            off += b.len();
            c.extend([
                off - 1,
                off.min(base.len() - 1),
                (off + 1).min(base.len() - 1),
            ]);
        }
        c.push(base.len() - 1);
        c.sort_unstable();
        c.dedup();
        c.retain(|&n| n < base.len());
        c
    };
    for n in cuts {
        out.push(case(
            format!("{name}: truncated to {n} bytes"),
            base[..n].to_vec(),
            any(),
        ));
    }

    // bit flips in the data buffer: the checksum catches every one
    for _ in 0..40 {
        let pos = data_start + rng.below(base.len() - data_start);
        let mut b = base.to_vec();
        b[pos] ^= 1 << rng.below(8);
        out.push(case(
            format!("{name}: data bit flip at {pos}"),
            b,
            Box::new(|e| matches!(e, ParseError::ChecksumMismatch { .. })),
        ));
    }

    // the header length prefix lies
    for claim in [
        u64::MAX,
        1 << 40,
        (1 << 20) + 1,
        base.len() as u64,
        hl as u64 + 1,
        hl as u64 - 1,
        0,
        1,
    ] {
        let mut b = base.to_vec();
        b[..8].copy_from_slice(&claim.to_le_bytes());
        out.push(case(format!("{name}: header length {claim}"), b, any()));
    }

    // lying dims and malformed values (data unchanged, so the checksum still holds)
    fn dims_lie(e: &ParseError) -> bool {
        matches!(
            e,
            ParseError::ShapeMismatch { .. }
                | ParseError::InvalidValue { .. }
                | ParseError::MissingTensor { .. }
                | ParseError::UnexpectedTensor { .. }
        )
    }
    let many_layers = vec!["8"; 40].join(",");
    for (key, value) in [
        (keys::OBS_DIM, "12"),
        (keys::OBS_DIM, "1"),
        (keys::OBS_DIM, "0"),
        (keys::OBS_DIM, "-1"),
        (keys::OBS_DIM, "abc"),
        (keys::OBS_DIM, "99999999999"),
        (keys::OBS_DIM, "18446744073709551616"),
        (keys::ACT_DIM, "4"),
        (keys::ACT_DIM, "4294967296"),
        (keys::HIDDEN, "256"),
        (keys::HIDDEN, "8"),
        (keys::HIDDEN, "256,256,256"),
        (keys::HIDDEN, "256,255"),
        (keys::HIDDEN, ""),
        (keys::HIDDEN, "256,,256"),
        (keys::HIDDEN, many_layers.as_str()),
        (keys::HIDDEN, "1000000000,1000000000"),
        (keys::BEHAVIOR_HIDDEN, "3000000000"),
        (keys::CRITIC_LAYERS, "1"),
    ] {
        let b = raw_safetensors(&tensors, &set_meta(&meta, key, value));
        let check: Check = if key.starts_with("behavior") || key.starts_with("critic") {
            any() // only meaningful when the component is present
        } else {
            Box::new(dims_lie)
        };
        out.push(case(format!("{name}: {key}={value:?}"), b, check));
    }

    // missing required metadata keys
    for key in [
        keys::FORMAT,
        keys::FORMAT_VERSION,
        keys::MODEL_VERSION,
        keys::ARCH,
        keys::OBS_DIM,
        keys::ACT_DIM,
        keys::HIDDEN,
        keys::ACTIVATION,
        keys::OUTPUT_ACTIVATION,
    ] {
        let mut m = meta.clone();
        m.remove(key);
        out.push(case(
            format!("{name}: no `{key}`"),
            raw_safetensors(&tensors, &m),
            Box::new(move |e| matches!(e, ParseError::MissingKey { key: k } if *k == key)),
        ));
    }
    out.push(case(
        format!("{name}: no __metadata__"),
        raw_safetensors_opt(&tensors, None),
        Box::new(|e| matches!(e, ParseError::NoMetadata)),
    ));

    // wrong format, versions and enumerations
    let injected = "1\", \"format\": \"evil";
    let huge = "9".repeat(100_000);
    for (key, value) in [
        (keys::FORMAT, "srpo-polici"),
        (keys::FORMAT, ""),
        (keys::FORMAT_VERSION, "2"),
        (keys::FORMAT_VERSION, "0"),
        (keys::FORMAT_VERSION, "999999999999"),
        (keys::FORMAT_VERSION, "1.0"),
        (keys::MODEL_VERSION, "-3"),
        (keys::MODEL_VERSION, injected),
        (keys::MODEL_VERSION, huge.as_str()),
        (keys::ARCH, "transformer"),
        (keys::ACTIVATION, "gelu"),
        (keys::OUTPUT_ACTIVATION, "RELU"),
        (keys::OBS_NORM, "maybe"),
        (keys::COMPONENTS, "unicorn"),
        (keys::COMPONENTS, "behavior,behavior"),
        (keys::SHA256, "zz"),
        (keys::SHA256, &"0".repeat(64)),
    ] {
        out.push(case(
            format!(
                "{name}: {key}={:?}",
                value.chars().take(40).collect::<String>()
            ),
            raw_safetensors(&tensors, &set_meta(&meta, key, value)),
            Box::new(|e| {
                matches!(
                    e,
                    ParseError::WrongFormat { .. }
                        | ParseError::UnsupportedFormatVersion { .. }
                        | ParseError::InvalidValue { .. }
                        | ParseError::ChecksumMismatch { .. }
                        | ParseError::MissingTensor { .. }
                        | ParseError::UnexpectedTensor { .. }
                )
            }),
        ));
    }

    // NaN and infinities in every tensor (checksum dropped so finiteness is what fails)
    let plain = without_sha(&meta);
    for (i, (tname, _, _, bytes)) in tensors.iter().enumerate() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut t = tensors.clone();
            let at = rng.below(bytes.len() / 4) * 4;
            t[i].3[at..at + 4].copy_from_slice(&bad.to_le_bytes());
            let want = tname.trim_start_matches("SRPO_policy.").to_string();
            out.push(case(
                format!("{name}: {bad} in `{tname}`"),
                raw_safetensors(&t, &plain),
                Box::new(
                    move |e| matches!(e, ParseError::NonFinite { tensor, .. } if *tensor == want),
                ),
            ));
        }
    }

    // a missing tensor, each in turn
    for i in 0..tensors.len() {
        let mut t = tensors.clone();
        let (gone, ..) = t.remove(i);
        out.push(case(
            format!("{name}: without `{gone}`"),
            raw_safetensors(&t, &plain),
            Box::new(|e| matches!(e, ParseError::MissingTensor { .. })),
        ));
    }

    // extra tensors
    for extra in [
        "net.6.weight",
        "foo",
        "critic.q0.q3.0.weight",
        "diffusion_behavior.main.blocks.9.fc1.weight",
        "SRPO_policy.obs_scale",
    ] {
        let mut t = tensors.clone();
        t.push((
            extra.to_string(),
            Dtype::F32,
            vec![2],
            f32_bytes(&[0.5, 0.5]),
        ));
        out.push(case(
            format!("{name}: extra `{extra}`"),
            raw_safetensors(&t, &plain),
            Box::new(|e| matches!(e, ParseError::UnexpectedTensor { .. })),
        ));
    }

    // duplicates: the same tensor under both spellings, and a repeated JSON key
    {
        let mut t = tensors.clone();
        let (n, d, s, b) = t[0].clone();
        t.push((format!("SRPO_policy.{n}"), d, s, b));
        out.push(case(
            format!("{name}: `{n}` twice, once prefixed"),
            raw_safetensors(&t, &plain),
            Box::new(|e| matches!(e, ParseError::DuplicateTensor { .. })),
        ));
        let header = String::from_utf8_lossy(&base[8..data_start]).to_string();
        let first = &tensors[0].0;
        let needle = format!("\"{first}\":");
        if let Some(pos) = header.find(&needle) {
            let entry_end = pos + header[pos..].find('}').unwrap_or(0) + 1;
            let dup = format!("{},{}", &header[pos..entry_end], &header[pos..]);
            let new_header = format!("{}{}", &header[..pos], dup);
            let mut b = (new_header.len() as u64).to_le_bytes().to_vec();
            b.extend(new_header.as_bytes());
            b.extend(&base[data_start..]);
            out.push(case(
                format!("{name}: JSON key `{first}` repeated"),
                b,
                Box::new(|e| matches!(e, ParseError::DuplicateTensor { .. })),
            ));
        }
    }

    // wrong dtypes
    for (i, (tname, _, shape, bytes)) in tensors.iter().enumerate().step_by(3) {
        let values: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        for (dtype, raw) in [
            (
                Dtype::F64,
                values
                    .iter()
                    .flat_map(|v| f64::from(*v).to_le_bytes())
                    .collect::<Vec<u8>>(),
            ),
            (Dtype::F16, bytes[..bytes.len() / 2].to_vec()),
            (Dtype::I32, bytes.clone()),
        ] {
            let mut t = tensors.clone();
            t[i] = (tname.clone(), dtype, shape.clone(), raw);
            out.push(case(
                format!("{name}: `{tname}` as {dtype}"),
                raw_safetensors(&t, &plain),
                Box::new(|e| matches!(e, ParseError::WrongDtype { .. })),
            ));
        }
    }

    // a shape that the header and metadata disagree on (same byte count)
    for (i, (tname, d, shape, bytes)) in tensors.iter().enumerate() {
        if shape.len() == 2 && shape[0] != shape[1] {
            let mut t = tensors.clone();
            t[i] = (tname.clone(), *d, vec![shape[1], shape[0]], bytes.clone());
            out.push(case(
                format!("{name}: `{tname}` transposed"),
                raw_safetensors(&t, &plain),
                Box::new(|e| matches!(e, ParseError::ShapeMismatch { .. })),
            ));
        }
    }

    // size limits
    out.push(Case {
        label: format!("{name}: over max_file_bytes"),
        bytes: base.to_vec(),
        limits: Limits {
            max_file_bytes: base.len() as u64 - 1,
            ..Limits::default()
        },
        check: Box::new(|e| matches!(e, ParseError::FileTooLarge { .. })),
    });
    out.push(Case {
        label: format!("{name}: over max_header_bytes"),
        bytes: base.to_vec(),
        limits: Limits {
            max_header_bytes: hl as u64 - 1,
            ..Limits::default()
        },
        check: Box::new(|e| matches!(e, ParseError::HeaderTooLarge { .. })),
    });
    out
}

/// `base` with its JSON header rewritten by `edit` (the data section kept as it is).
fn with_header(base: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let n = header_len(base);
    let mut header: serde_json::Value =
        serde_json::from_slice(&base[8..8 + n]).unwrap_or_else(|e| panic!("{e}"));
    edit(&mut header);
    let mut json = serde_json::to_vec(&header).unwrap_or_else(|e| panic!("{e}"));
    while !json.len().is_multiple_of(8) {
        json.push(b' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend(json);
    out.extend(&base[8 + n..]);
    out
}

/// The tensors of a header, sorted by where their data starts.
fn by_offset(h: &serde_json::Value) -> Vec<String> {
    let mut names: Vec<(u64, String)> = h
        .as_object()
        .map(|o| {
            o.iter()
                .filter(|(k, _)| *k != "__metadata__")
                .map(|(k, v)| (v["data_offsets"][0].as_u64().unwrap_or(0), k.clone()))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names.into_iter().map(|(_, k)| k).collect()
}

/// Lies about where the tensors are: overlapping, reversed, out-of-range and holed offsets,
/// zero-size tensors in place of real ones and beside them.
fn layout_lies(name: &str, base: &[u8]) -> Vec<Case> {
    let mut out = Vec::new();
    let edit = |f: &dyn Fn(&mut serde_json::Value, &[String])| {
        with_header(base, |h| {
            let order = by_offset(h);
            f(h, &order)
        })
    };
    out.push(case(
        format!("{name}: second tensor overlaps the first"),
        edit(&|h, o| h[&o[1]]["data_offsets"] = h[&o[0]]["data_offsets"].clone()),
        any(),
    ));
    out.push(case(
        format!("{name}: two tensors half overlapping"),
        edit(&|h, o| {
            let (b, e) = (
                h[&o[1]]["data_offsets"][0].as_u64().unwrap_or(0),
                h[&o[1]]["data_offsets"][1].as_u64().unwrap_or(0),
            );
            h[&o[1]]["data_offsets"] = serde_json::json!([b - 4, e - 4]);
        }),
        any(),
    ));
    out.push(case(
        format!("{name}: begin after end"),
        edit(&|h, o| {
            let d = h[&o[0]]["data_offsets"].clone();
            h[&o[0]]["data_offsets"] = serde_json::json!([d[1], d[0]]);
        }),
        any(),
    ));
    out.push(case(
        format!("{name}: last tensor ends past the data"),
        edit(&|h, o| {
            let last = &o[o.len() - 1];
            let b = h[last]["data_offsets"][0].as_u64().unwrap_or(0);
            h[last]["data_offsets"] = serde_json::json!([b, u64::MAX]);
        }),
        any(),
    ));
    out.push(case(
        format!("{name}: a hole between two tensors"),
        edit(&|h, o| {
            for t in &o[1..] {
                let d = &h[t]["data_offsets"];
                let (b, e) = (d[0].as_u64().unwrap_or(0), d[1].as_u64().unwrap_or(0));
                h[t]["data_offsets"] = serde_json::json!([b + 4, e + 4]);
            }
        }),
        any(),
    ));
    let (tensors, meta) = explode(base);
    let mut zero = tensors.clone();
    zero[0].2 = vec![0];
    zero[0].3.clear();
    out.push(case(
        format!("{name}: {} as a zero-size tensor", zero[0].0),
        raw_safetensors(&zero, &meta),
        any(),
    ));
    let mut extra = tensors.clone();
    extra.push(("empty".into(), Dtype::F32, vec![0, 4], Vec::new()));
    out.push(case(
        format!("{name}: an extra zero-size tensor"),
        raw_safetensors(&extra, &meta),
        any(),
    ));
    out
}

fn polyglots(rng: &mut Rng) -> Vec<Case> {
    let mut out = Vec::new();
    for n in [0usize, 1, 7, 8, 9, 64, 4096] {
        let b: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
        out.push(case(format!("random {n} bytes"), b, any()));
    }
    let pth = std::fs::read(hopper_dir().join("policy_hopper_seed0.pth"))
        .unwrap_or_else(|e| panic!("{e}"));
    out.push(case("a .pth zip archive", pth, any()));
    let mut png_like = b"\x89PNG\r\n\x1a\n".to_vec();
    png_like.extend(b"{\"__metadata__\":{}}");
    out.push(case("PNG magic + JSON", png_like, any()));
    let json = br#"{"__metadata__":{"format":"srpo-policy"}}"#;
    let mut b = (json.len() as u64).to_le_bytes().to_vec();
    b.extend(json);
    out.push(case(
        "metadata only, no tensors",
        b,
        Box::new(|e| matches!(e, ParseError::MissingKey { .. })),
    ));
    let mut b = 2u64.to_le_bytes().to_vec();
    b.extend(b"[]");
    out.push(case("a JSON array header", b, any()));
    out
}

#[test]
fn every_hostile_file_is_a_typed_error_within_a_memory_bound() {
    let mut rng = Rng(0x5eed);
    let tiny = tiny_full_model(9, 4)
        .to_bytes()
        .unwrap_or_else(|e| panic!("{e}"));
    let hopper = hopper_model_bytes();
    // both bases are valid to begin with
    for b in [&tiny, &hopper] {
        ModelFile::parse(b).unwrap_or_else(|e| panic!("base file invalid: {e}"));
    }
    let mut cases = mutations("tiny", &tiny, &mut rng, true);
    cases.extend(mutations("hopper", &hopper, &mut rng, false));
    cases.extend(layout_lies("tiny", &tiny));
    cases.extend(polyglots(&mut rng));
    assert!(cases.len() >= 200, "only {} cases", cases.len());

    let mut by_kind: BTreeMap<String, usize> = BTreeMap::new();
    let mut worst_ratio = 0.0f64;
    for c in &cases {
        let mut result = None;
        let info = allocation_counter::measure(|| {
            result = Some(catch_unwind(AssertUnwindSafe(|| {
                ModelFile::parse_with_limits(&c.bytes, &c.limits)
            })));
        });
        let err = match result {
            Some(Ok(Err(e))) => e,
            Some(Ok(Ok(_))) => panic!("{}: accepted", c.label),
            Some(Err(_)) | None => panic!("{}: parser panicked", c.label),
        };
        assert!((c.check)(&err), "{}: unexpected error kind: {err}", c.label);
        // no allocation beyond a small multiple of the input, whatever the header claims
        let bound = 3 * c.bytes.len() as u64 + (1 << 20);
        assert!(
            info.bytes_max <= bound,
            "{}: {} bytes allocated for a {}-byte input",
            c.label,
            info.bytes_max,
            c.bytes.len()
        );
        worst_ratio = worst_ratio.max(info.bytes_max as f64 / (c.bytes.len() as f64 + 1.0));
        let kind = format!("{err:?}");
        let kind = kind.split([' ', '{', '(']).next().unwrap_or("").to_string();
        *by_kind.entry(kind).or_default() += 1;
    }
    eprintln!(
        "{} hostile files rejected; by error: {by_kind:?}; worst peak/input ratio {worst_ratio:.2}",
        cases.len()
    );
    // `SRPO_WRITE_HOSTILE_CORPUS=DIR` writes the small cases (not the hopper-sized ones) as
    // files: that is how testdata/hostile (and the fuzzer's seeds) were made
    if let Some(dir) = std::env::var_os("SRPO_WRITE_HOSTILE_CORPUS") {
        let dir = std::path::PathBuf::from(dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        // one file per kind of fault (not every tensor's NaN, not every truncation length)
        let mut kinds = std::collections::HashSet::new();
        let mut i = 0;
        for c in &cases {
            let name: String = c
                .label
                .chars()
                .map(|ch| if ch.is_ascii_alphanumeric() { ch } else { '_' })
                .take(60)
                .collect();
            let kind: String = if c.label.contains("truncated to") {
                name.clone()
            } else if c.label.contains("bit flip") {
                // a handful of flips, not one per position
                format!("flip{}", kinds.len() % 8)
            } else {
                name.chars().take(32).collect()
            };
            let truncation_kept = c
                .label
                .strip_suffix(" bytes")
                .and_then(|l| l.rsplit(' ').next())
                .and_then(|n| n.parse::<usize>().ok())
                .is_none_or(|n| n < 10 || n % 2000 == 0);
            if c.label.starts_with("hopper")
                || c.bytes.len() > 64 * 1024
                || !truncation_kept
                || !kinds.insert(kind)
                || ModelFile::parse(&c.bytes).is_ok()
            {
                continue;
            }
            std::fs::write(dir.join(format!("{i:03}-{name}.bin")), &c.bytes)
                .unwrap_or_else(|e| panic!("{e}"));
            i += 1;
        }
    }
}

/// The committed hostile corpus (`testdata/hostile`, also the fuzzer's seeds): every file is
/// a typed error, within the same memory bound, never a panic.
#[test]
fn every_committed_hostile_file_is_rejected() {
    let dir = srpo_tests::testdata().join("hostile");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = e.unwrap_or_else(|e| panic!("{e}")).path();
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let mut result = None;
        let info = allocation_counter::measure(|| {
            result = Some(catch_unwind(|| ModelFile::parse(&bytes)));
        });
        match result {
            Some(Ok(Err(_))) => {}
            Some(Ok(Ok(_))) => panic!("{}: accepted", path.display()),
            _ => panic!("{}: parser panicked", path.display()),
        }
        assert!(
            info.bytes_max <= 3 * bytes.len() as u64 + (1 << 20),
            "{}: {} bytes allocated",
            path.display(),
            info.bytes_max
        );
        n += 1;
    }
    assert!(n >= 100, "only {n} committed hostile files");
}

/// A flipped bit anywhere is either rejected, or (informational metadata only) loads the very
/// same weights: a flip can never change what the policy computes unnoticed.
#[test]
fn a_bit_flip_never_changes_the_weights_silently() {
    let mut rng = Rng(0xF11F);
    let base = tiny_full_model(5, 6);
    let bytes = base.to_bytes().unwrap_or_else(|e| panic!("{e}"));
    let mut accepted = 0;
    for _ in 0..2000 {
        let mut b = bytes.clone();
        let pos = rng.below(b.len());
        b[pos] ^= 1 << rng.below(8);
        match catch_unwind(|| ModelFile::parse(&b)) {
            Ok(Ok(m)) => {
                accepted += 1;
                assert_eq!(m.policy, base.policy, "flip at {pos}");
                assert_eq!(m.behavior, base.behavior, "flip at {pos}");
                assert_eq!(m.critic, base.critic, "flip at {pos}");
                assert_eq!(
                    m.info.model_version, base.info.model_version,
                    "flip at {pos}"
                );
            }
            Ok(Err(_)) => {}
            Err(_) => panic!("parser panicked on a flip at {pos}"),
        }
    }
    eprintln!("2000 random bit flips: {accepted} accepted with identical weights");
}

#[test]
fn a_claimed_gigabyte_dim_is_refused_before_allocation() {
    let tiny = tiny_full_model(1, 1)
        .to_bytes()
        .unwrap_or_else(|e| panic!("{e}"));
    let (tensors, meta): (Vec<RawTensor>, _) = explode(&tiny);
    let b = raw_safetensors(&tensors, &set_meta(&meta, keys::OBS_DIM, "1000000000"));
    let info = allocation_counter::measure(|| {
        let err = ModelFile::parse(&b).expect_err("lying dims");
        assert!(err.to_string().contains("obs_dim"), "{err}");
    });
    assert!(info.bytes_max < 1 << 20, "{} bytes", info.bytes_max);
}

/// Every file of a directory with its bytes: what a refused import must leave untouched.
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| {
            let path = e.unwrap_or_else(|e| panic!("{e}")).path();
            let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
            (name.unwrap_or_default(), bytes)
        })
        .collect()
}

/// `srpo-model import FILE --out DIR`: (success, stderr).
fn import(file: &Path, out: &Path) -> (bool, String) {
    let o = Command::new(cargo_bin("srpo-model-cli", "srpo-model"))
        .arg("import")
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap_or_else(|e| panic!("srpo-model import: {e}"));
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// `srpo-model import` of every committed hostile state_dict (`testdata/hostile-state-dicts`,
/// with the field each error must name) and of every committed hostile model file: refused
/// with a message naming the file, before anything reaches the output directory (no file, no
/// lock, no version number used, a missing directory not created); what it does accept is a
/// file the full validator loads. `srpo-model inspect` refuses every hostile state_dict too.
#[test]
fn a_refused_import_leaves_the_output_directory_exactly_as_it_was() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let models = dir.path().join("models");
    let missing = dir.path().join("never-created");
    let corpus = srpo_tests::testdata().join("hostile-state-dicts");
    let manifest: BTreeMap<String, Option<String>> = serde_json::from_slice(
        &std::fs::read(corpus.join("manifest.json")).unwrap_or_else(|e| panic!("{e}")),
    )
    .unwrap_or_else(|e| panic!("manifest.json: {e}"));
    // the controls import: the hostile variants fail for their fault, not for the base
    for (name, _) in manifest.iter().filter(|(_, field)| field.is_none()) {
        let (ok, err) = import(&corpus.join(name), &models);
        assert!(ok, "{name}: {err}");
    }
    let before = snapshot(&models);
    assert!(before.contains_key(".srpo-versions.lock"), "{before:?}");
    let mut refused = 0;
    for (name, field) in manifest.iter().filter_map(|(n, f)| Some((n, f.as_ref()?))) {
        let path = corpus.join(name);
        for out in [&models, &missing] {
            let (ok, err) = import(&path, out);
            assert!(!ok, "{name}: accepted");
            assert!(
                err.contains(&path.display().to_string()) && err.contains(field.as_str()),
                "{name}: the message names neither the file nor `{field}`: {err}"
            );
        }
        assert_eq!(snapshot(&models), before, "{name} changed the directory");
        assert!(!missing.exists(), "{name} created the output directory");
        let inspect = Command::new(cargo_bin("srpo-model-cli", "srpo-model"))
            .arg("inspect")
            .arg(&path)
            .output()
            .unwrap_or_else(|e| panic!("srpo-model inspect: {e}"));
        assert!(!inspect.status.success(), "inspect accepted {name}");
        refused += 1;
    }
    assert!(refused >= 10, "only {refused} hostile state_dicts");
    let hostile = srpo_tests::testdata().join("hostile");
    let (mut accepted, mut total) = (0, 0);
    for e in std::fs::read_dir(&hostile).unwrap_or_else(|e| panic!("{e}")) {
        let path = e.unwrap_or_else(|e| panic!("{e}")).path();
        total += 1;
        let (ok, err) = import(&path, &models);
        if ok {
            // a valid plain state_dict (no model-file metadata to contradict it)
            let after = snapshot(&models);
            let new: Vec<&String> = after.keys().filter(|k| !before.contains_key(*k)).collect();
            assert_eq!(new.len(), 1, "{}: {new:?}", path.display());
            let written = models.join(new[0]);
            ModelFile::read(&written).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            std::fs::remove_file(&written).unwrap_or_else(|e| panic!("{e}"));
            accepted += 1;
        } else {
            assert!(
                err.contains(&path.display().to_string()),
                "the message does not name the file: {err}"
            );
        }
        assert_eq!(snapshot(&models), before, "{}", path.display());
    }
    eprintln!(
        "{refused} hostile state_dicts and {} of {total} hostile model files refused by import",
        total - accepted
    );
    assert!(accepted <= 2, "{accepted} hostile model files imported");
}
