//! `vla-prune calib --libero-hdf5`: LIBERO demonstration files (robomimic layout) made here with the
//! hdf5 crate's writer. The feature tests need `--features hdf5` (and libhdf5); without the feature the
//! command must say how to get it.
//!
//! `cargo test -p vla-tools --features hdf5 --locked --test calib_hdf5`

use std::path::Path;
use std::process::{Command, Output};

use vla_tools::prune::calib;

fn prune() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla-prune"))
}

fn run(args: &[&str], extra: &[&Path]) -> Output {
    let mut c = prune();
    // See `no_file_locks`: reading needs no lock.
    c.env("HDF5_USE_FILE_LOCKING", "FALSE");
    c.args(args);
    for p in extra {
        c.arg(p);
    }
    c.output().expect("run vla-prune")
}

#[test]
fn instruction_from_libero_file_names() {
    let f = |s: &str| calib::instruction_from_file_name(Path::new(s));
    assert_eq!(f("put_the_black_bowl_on_the_plate_demo.hdf5"), "put the black bowl on the plate");
    assert_eq!(
        f("/x/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket_demo.hdf5"),
        "put both the alphabet soup and the tomato sauce in the basket"
    );
    assert_eq!(
        f("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5"),
        "turn on the stove and put the moka pot on it"
    );
    assert!(calib::is_noop(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], None));
    assert!(calib::is_noop(&[0.0; 7], Some(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])));
    assert!(!calib::is_noop(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], Some(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])));
    assert!(!calib::is_noop(&[0.01, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], None));
}

#[cfg(not(feature = "hdf5"))]
#[test]
fn without_the_feature_hdf5_input_says_how_to_build_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("calib.json");
    for flag in ["--hdf5", "--libero-hdf5"] {
        let o = run(&["calib", flag, "demo.hdf5", "--out"], &[&out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(err.contains("--features hdf5") && err.contains("demo.hdf5") && err.contains("libhdf5-dev"), "{err}");
        assert!(!out.exists());
    }
}

#[cfg(feature = "hdf5")]
mod with_hdf5 {
    use super::*;
    use hdf5::types::VarLenUnicode;
    use ndarray::{Array2, Array4};
    use std::collections::BTreeMap;
    use vla_runtime::image::{rotate_180, RgbImage};
    use vla_tools::prune::calib::CalibSet;

    const HW: usize = 128;

    struct Demo {
        pixels: Vec<u8>,
        actions: Vec<f64>,
        t: usize,
    }

    fn lcg(state: &mut u64) -> u64 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        *state >> 33
    }

    /// `t` frames of random-ish pixels (with a gradient so the 180° rotation is visible) and non-zero
    /// actions whose gripper alternates in blocks; step `noop` (if any) is a no-op.
    fn demo(seed: u64, t: usize, noop: Option<usize>) -> Demo {
        let mut s = seed;
        let mut pixels = Vec::with_capacity(t * HW * HW * 3);
        for k in 0..t {
            for y in 0..HW {
                for x in 0..HW {
                    let r = lcg(&mut s) as u8;
                    pixels.extend_from_slice(&[r, (y * 2) as u8, (x + 17 * k) as u8]);
                }
            }
        }
        let mut actions = Vec::with_capacity(t * 7);
        for k in 0..t {
            for _ in 0..6 {
                actions.push((lcg(&mut s) % 2001) as f64 / 1000.0 - 1.0 + 0.0005);
            }
            actions.push(if (k / 3) % 2 == 0 { -1.0 } else { 1.0 });
        }
        if let Some(k) = noop {
            let g = actions[(k - 1) * 7 + 6];
            actions[k * 7..k * 7 + 7].copy_from_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, g]);
        }
        Demo { pixels, actions, t }
    }

    /// HDF5 file locks off in this process, before its first HDF5 call (every test writes a file
    /// first): tests running in parallel threads saw a freshly written and closed file refuse its
    /// reader's lock (errno 11), in-process and in the CLI.
    fn no_file_locks() {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE"));
    }

    /// A LIBERO-layout file: `data/demo_<i>/{obs/agentview_rgb, actions}`, `data.problem_info` if given.
    fn write_libero(path: &Path, demos: &[Demo], problem_info: Option<&str>, with_actions: bool) {
        no_file_locks();
        let f = hdf5::File::create(path).unwrap();
        let data = f.create_group("data").unwrap();
        if let Some(li) = problem_info {
            let pi = serde_json::json!({"problem_name": "libero_tabletop_manipulation", "domain_name": "table", "language_instruction": li});
            let v: VarLenUnicode = pi.to_string().parse().unwrap();
            data.new_attr::<VarLenUnicode>().create("problem_info").unwrap().write_scalar(&v).unwrap();
        }
        data.new_attr::<u64>()
            .create("total")
            .unwrap()
            .write_scalar(&(demos.iter().map(|d| d.t).sum::<usize>() as u64))
            .unwrap();
        for (i, d) in demos.iter().enumerate() {
            let g = data.create_group(&format!("demo_{i}")).unwrap();
            let obs = g.create_group("obs").unwrap();
            let img = Array4::from_shape_vec((d.t, HW, HW, 3), d.pixels.clone()).unwrap();
            obs.new_dataset_builder().with_data(&img).create("agentview_rgb").unwrap();
            if with_actions || i == 0 {
                let a = Array2::from_shape_vec((d.t, 7), d.actions.clone()).unwrap();
                g.new_dataset_builder().with_data(&a).create("actions").unwrap();
            }
        }
    }

    fn calib_ok(args: &[&str], paths: &[&Path]) -> serde_json::Value {
        let o = run(args, paths);
        assert!(o.status.success(), "{args:?} failed: {}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).expect("one JSON summary")
    }

    fn frame_of(d: &Demo, t: usize) -> RgbImage {
        let n = HW * HW * 3;
        RgbImage::new(HW as u32, HW as u32, d.pixels[t * n..(t + 1) * n].to_vec()).unwrap()
    }

    /// `img[::-1, ::-1]` written out.
    fn flip(img: &RgbImage) -> RgbImage {
        let (w, h) = (img.width as usize, img.height as usize);
        let mut data = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let s = ((h - 1 - y) * w + (w - 1 - x)) * 3;
                data[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&img.data[s..s + 3]);
            }
        }
        RgbImage::new(img.width, img.height, data).unwrap()
    }

    #[test]
    fn same_seed_same_set_pixels_match_the_file_and_seed_changes_the_choice() {
        let tmp = tempfile::tempdir().unwrap();
        let h5 = tmp.path().join("put_the_black_bowl_on_the_plate_demo.hdf5");
        let demos = [demo(1, 6, None), demo(2, 7, Some(2))];
        write_libero(&h5, &demos, Some("pick up the black bowl and place it on the plate"), true);
        let (a, b) = (tmp.path().join("a/calib.json"), tmp.path().join("b/calib.json"));
        std::fs::create_dir_all(a.parent().unwrap()).unwrap();
        std::fs::create_dir_all(b.parent().unwrap()).unwrap();
        let args = ["calib", "--json", "-n", "4", "--heldout", "3", "--seed", "7", "--libero-hdf5"];

        let s1 = calib_ok(&args, &[&h5, Path::new("--out"), &a]);
        let text1 = std::fs::read_to_string(&a).unwrap();
        let s2 = calib_ok(&args, &[&h5, Path::new("--out"), &a]);
        assert_eq!(std::fs::read_to_string(&a).unwrap(), text1, "same seed, same output → identical files");
        assert_eq!(s1, s2);
        // Elsewhere: identical but for the frames folder.
        calib_ok(&args, &[&h5, Path::new("--out"), &b]);
        let (ca, cb) = (CalibSet::load(&a).unwrap(), CalibSet::load(&b).unwrap());
        let dir_a = ca.source["frames_dir"].as_str().unwrap().to_string();
        let dir_b = cb.source["frames_dir"].as_str().unwrap().to_string();
        assert_ne!(dir_a, dir_b);
        assert_eq!(std::fs::read_to_string(&b).unwrap().replace(&dir_b, &dir_a), text1);

        // 13 steps, demo_1 step 2 a no-op → 12 candidates; 4 + 3 chosen, disjoint.
        assert_eq!(s1["frames_total"], 12);
        assert_eq!((ca.samples.len(), ca.heldout.len(), ca.n), (4, 3, 4));
        assert_eq!(ca.source["kind"], "libero_hdf5");
        assert_eq!(ca.source["files"][0]["noops_skipped"], 1);
        assert_eq!(ca.source["files"][0]["instruction_from"], "problem_info");
        assert!(ca.libero_image, "the consumers apply the LIBERO eval transform (its 180° rotation)");
        let ids: Vec<usize> = ca.samples.iter().map(|f| f.id).collect();
        assert!(ca.heldout.iter().all(|f| !ids.contains(&f.id)));

        // Every chosen frame: provenance recorded, PNG beside the calibration file = the file's pixels
        // as stored, whose 180° rotation (applied at use) is img[::-1, ::-1]; action with the gripper
        // converted; the instruction from problem_info.
        let picks: BTreeMap<u64, &serde_json::Value> =
            ca.source["frames"].as_array().unwrap().iter().map(|p| (p["id"].as_u64().unwrap(), p)).collect();
        assert_eq!(picks.len(), 7);
        for f in ca.samples.iter().chain(ca.heldout.iter()) {
            let p = picks[&(f.id as u64)];
            let demo_name = p["demo"].as_str().unwrap();
            let t = p["t"].as_u64().unwrap() as usize;
            assert_eq!(f.t, Some(t as u64));
            assert_eq!(
                f.episode.as_deref(),
                Some(format!("put_the_black_bowl_on_the_plate_demo.hdf5/{demo_name}").as_str())
            );
            assert_eq!(p["file"].as_str().unwrap(), h5.display().to_string());
            assert_eq!(p["image"].as_str().unwrap(), f.image);
            assert!(Path::new(&f.image).is_absolute() && f.image.starts_with(&dir_a), "{}", f.image);
            assert!(Path::new(&dir_a).starts_with(std::fs::canonicalize(a.parent().unwrap()).unwrap()));
            let d = &demos[demo_name.strip_prefix("demo_").unwrap().parse::<usize>().unwrap()];
            assert!(!(demo_name == "demo_1" && t == 2), "the no-op step is never a candidate");
            let png = RgbImage::open(&f.image).unwrap();
            let raw = frame_of(d, t);
            assert_eq!(png, raw, "{}: the stored pixels", f.image);
            assert_eq!(rotate_180(&png), flip(&raw), "the rotation the consumers apply is img[::-1, ::-1]");
            assert_ne!(rotate_180(&png), raw);
            let want: Vec<f64> = d.actions[t * 7..t * 7 + 7].to_vec();
            // (serde_json's default float parser may be off by one ulp on the reload)
            assert!(
                f.action[..6].iter().zip(&want[..6]).all(|(x, y)| (x - y).abs() < 1e-12),
                "{:?} vs {want:?}",
                f.action
            );
            assert_eq!(f.action[6], calib::libero_raw_gripper(want[6]));
            assert_eq!(f.instruction, "pick up the black bowl and place it on the plate");
            assert_eq!(f.task, f.instruction);
        }

        // Another seed, another choice.
        let c = tmp.path().join("c.json");
        let s3 = calib_ok(
            &["calib", "--json", "-n", "4", "--heldout", "3", "--seed", "8", "--libero-hdf5"],
            &[&h5, Path::new("--out"), &c],
        );
        assert_ne!(s3["samples"], s1["samples"], "seed 8 vs 7");
        assert_eq!(s3["frames_total"], 12);
    }

    #[test]
    fn files_and_folders_instruction_from_the_file_name_and_keep_noops() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("libero_10");
        std::fs::create_dir_all(&dir).unwrap();
        let f1 = dir.join("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket_demo.hdf5");
        let f2 = dir.join("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5");
        write_libero(&f1, &[demo(3, 5, Some(1)), demo(4, 6, None)], None, true);
        write_libero(&f2, &[demo(5, 5, None)], Some("turn on the stove"), true);
        let out = tmp.path().join("calib.json");
        // Default -n 30 > 15 candidates: all of them.
        let s = calib_ok(&["calib", "--json", "--heldout", "0", "--hdf5"], &[&dir, Path::new("--out"), &out]);
        assert_eq!(s["frames_total"], 15);
        assert_eq!(s["n"], 15);
        assert_eq!(s["tasks"], 2);
        let c = CalibSet::load(&out).unwrap();
        // Sorted by name: KITCHEN... first.
        assert_eq!(c.source["files"][0]["path"], f2.display().to_string());
        assert_eq!(c.source["files"][1]["instruction_from"], "file name");
        assert_eq!(c.samples[0].instruction, "turn on the stove");
        assert_eq!(c.samples[5].instruction, "put both the alphabet soup and the tomato sauce in the basket");
        assert_eq!(c.samples[5].t, Some(0));
        assert_eq!(c.samples[6].t, Some(2), "demo_0 step 1 is a no-op");
        // The same files named one by one, no-ops kept.
        let s = calib_ok(
            &["calib", "--json", "--heldout", "0", "--keep-noops", "--libero-hdf5"],
            &[&f2, &f1, Path::new("--out"), &out],
        );
        assert_eq!(s["frames_total"], 16);
        assert_eq!(CalibSet::load(&out).unwrap().samples[6].t, Some(1));
    }

    #[test]
    fn missing_actions_names_the_file_and_dataset() {
        let tmp = tempfile::tempdir().unwrap();
        let h5 = tmp.path().join("open_the_top_drawer_demo.hdf5");
        write_libero(&h5, &[demo(6, 5, None), demo(7, 5, None)], None, false);
        let out = tmp.path().join("calib.json");
        let o = run(&["calib", "--libero-hdf5"], &[&h5, Path::new("--out"), &out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(err.contains(&h5.display().to_string()) && err.contains("data/demo_1/actions"), "{err}");
        assert!(err.contains("missing dataset"), "{err}");
        assert!(!out.exists());
        // Not an HDF5 file at all.
        let bad = tmp.path().join("bad_demo.hdf5");
        std::fs::write(&bad, b"not hdf5").unwrap();
        let o = run(&["calib", "--libero-hdf5"], &[&bad, Path::new("--out"), &out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("bad_demo.hdf5"), "{err}");
        // A library call, same message.
        let e = calib::read_libero_hdf5(&h5).unwrap_err().to_string();
        assert!(e.contains("data/demo_1/actions"), "{e}");
    }
}
