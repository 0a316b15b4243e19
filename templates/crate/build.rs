//! Compiles the CasADi-generated C kernels with the system C compiler and links them
//! statically. No external crates: the compiler is found from TARGET_CC, CC_<target>, CC (in
//! that order, as the `cc` crate does) or `cc`; flags come from CFLAGS / TARGET_CFLAGS
//! (appended after the defaults `-O3 -ffp-contract=off`); the archiver from TARGET_AR,
//! AR_<target>, AR or `ar`.
//!
//! `-ffp-contract=off`: gcc fuses `a*b + c` into one FMA wherever the target has it (aarch64,
//! x86-64 with `-march=haswell`...) and not on baseline x86-64, so the same crate gave other
//! bits, other iteration counts and converged costs 7e-5 apart on aarch64. Without contraction
//! every build computes the kernels the same way (aarch64 under qemu equals x86-64 bit for bit;
//! docs/embedding.md). `CFLAGS=-ffp-contract=fast` brings contraction back.

use std::env;
use std::path::PathBuf;
use std::process::{exit, Command};

fn tool(kind: &str, target: &str, default: &str) -> (String, Vec<String>) {
    let target_us = target.replace('-', "_");
    let candidates = [
        format!("TARGET_{kind}"),
        format!("{kind}_{target}"),
        format!("{kind}_{target_us}"),
        kind.to_string(),
    ];
    for var in &candidates {
        println!("cargo:rerun-if-env-changed={var}");
    }
    for var in &candidates {
        if let Ok(v) = env::var(var) {
            let mut parts = v.split_whitespace().map(String::from);
            if let Some(prog) = parts.next() {
                return (prog, parts.collect());
            }
        }
    }
    (default.to_string(), Vec::new())
}

fn flags(target: &str) -> Vec<String> {
    let target_us = target.replace('-', "_");
    let candidates = [
        "TARGET_CFLAGS".to_string(),
        format!("CFLAGS_{target}"),
        format!("CFLAGS_{target_us}"),
        "CFLAGS".to_string(),
    ];
    for var in &candidates {
        println!("cargo:rerun-if-env-changed={var}");
    }
    // Optimise, without FMA contraction (see above); flags from the environment come after,
    // so they win.
    let mut out = vec!["-O3".to_string(), "-ffp-contract=off".to_string()];
    for var in &candidates {
        if let Ok(v) = env::var(var) {
            out.extend(v.split_whitespace().map(String::from));
            break;
        }
    }
    out
}

fn run(cmd: &mut Command, what: &str, hint: &str) {
    match cmd.status() {
        Ok(s) if s.success() => {}
        Ok(s) => {
            eprintln!("error: {what} failed ({s}): {cmd:?}");
            exit(1);
        }
        Err(e) => {
            eprintln!(
                "error: could not run {what} `{:?}`: {e}\n{hint}",
                cmd.get_program()
            );
            exit(1);
        }
    }
}

fn main() {
    let target = env::var("TARGET").unwrap_or_default();
    let host = env::var("HOST").unwrap_or_default();
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let default_cc = if target == host {
        "cc".to_string()
    } else {
        format!("{target}-gcc")
    };
    let default_ar = if target == host {
        "ar".to_string()
    } else {
        format!("{target}-ar")
    };
    let (cc, cc_args) = tool("CC", &target, &default_cc);
    let (ar, ar_args) = tool("AR", &target, &default_ar);
    let hint = format!(
        "cnmpc-gen needs a C compiler for target {target}. Install one (e.g. `apt-get install \
         gcc` for the host, or `gcc-aarch64-linux-gnu` for aarch64) or point TARGET_CC / \
         CC_{} at it.",
        target.replace('-', "_")
    );
    let mut objects = Vec::new();
    let mut sources: Vec<PathBuf> = std::fs::read_dir("c")
        .expect("the crate has a c/ folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "c"))
        .collect();
    sources.sort();
    println!("cargo:rerun-if-changed=c");
    for src in &sources {
        println!("cargo:rerun-if-changed={}", src.display());
        let obj = out.join(src.file_stem().unwrap()).with_extension("o");
        let mut cmd = Command::new(&cc);
        cmd.args(&cc_args)
            .args(flags(&target))
            .args(["-fPIC", "-c"])
            .arg(src)
            .arg("-o")
            .arg(&obj);
        run(&mut cmd, "the C compiler", &hint);
        objects.push(obj);
    }
    let lib = out.join("libcnmpc_kernels.a");
    let _ = std::fs::remove_file(&lib);
    let mut cmd = Command::new(&ar);
    cmd.args(&ar_args).arg("crs").arg(&lib).args(&objects);
    run(&mut cmd, "the archiver", &hint);
    println!("cargo:rustc-link-search=native={}", out.display());
    println!("cargo:rustc-link-lib=static=cnmpc_kernels");
    println!("cargo:rustc-link-lib=m");
}
