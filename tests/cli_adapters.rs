//! `topodiffuser adapters`: the adapters it lists, and the choice it reports, are the ones the
//! engine makes.

use std::process::Command;

use topodiffuser::gpu::{test_context, ADAPTER_ENV};

const BIN: &str = env!("CARGO_BIN_EXE_topodiffuser");

/// Runs `adapters` with `TOPODIFFUSER_ADAPTER` set to `filter` (unset for `None`) and returns its
/// stdout, after checking that it succeeded.
fn adapters(filter: Option<&str>) -> String {
    let mut cmd = Command::new(BIN);
    cmd.arg("adapters");
    match filter {
        Some(f) => cmd.env(ADAPTER_ENV, f),
        None => cmd.env_remove(ADAPTER_ENV),
    };
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !stderr.contains("panicked"), "adapters failed: {stderr}");
    String::from_utf8(out.stdout).unwrap()
}

fn line_after<'a>(stdout: &'a str, prefix: &str) -> &'a str {
    let line = stdout.lines().find(|l| l.starts_with(prefix));
    line.unwrap_or_else(|| panic!("no `{prefix}` line in:\n{stdout}"))[prefix.len()..].trim()
}

#[test]
fn the_adapter_ranked_first_is_the_one_the_gpu_backend_opens() {
    let Some(ctx) = test_context() else { return };
    // The tests open their adapter with no name filter (`AdapterPolicy::Any`), as `--backend gpu`.
    if let Some(name) = std::env::var(ADAPTER_ENV).ok().filter(|v| !v.trim().is_empty()) {
        // With a name filter `adapters` ranks every adapter but opens the named one, so the
        // check below does not apply: said aloud, and refused where a skip is not allowed.
        assert!(
            std::env::var_os(topodiffuser::gpu::REQUIRE_GPU_ENV).is_none(),
            "{ADAPTER_ENV}={name} is set: this test checks the unfiltered choice; unset it"
        );
        eprintln!("SKIPPED: {ADAPTER_ENV}={name} is set; the adapter ranked first is checked without a filter");
        return;
    }
    let stdout = adapters(None);
    let opened = ctx.gpu.describe();
    assert_eq!(line_after(&stdout, "--backend gpu opens:"), opened, "{stdout}");
    let first = line_after(&stdout, "  1. ");
    assert!(first.starts_with(&opened), "ranked first: `{first}`, opened: `{opened}`");
    // CI's adapter is lavapipe: auto refuses a software adapter and stays on the CPU.
    if !topodiffuser::gpu::device::is_real_gpu(ctx.gpu.info.device_type) {
        assert!(first.ends_with("(software)"), "{first}");
        assert!(line_after(&stdout, "--backend auto opens:").starts_with("none: the CPU path"), "{stdout}");
    }
}

#[test]
fn a_name_filter_that_matches_nothing_is_reported_with_what_was_found() {
    let stdout = adapters(Some("no-such-adapter"));
    assert!(stdout.contains("TOPODIFFUSER_ADAPTER=`no-such-adapter`: only adapters whose name contains it"), "{stdout}");
    for backend in ["gpu", "auto"] {
        let choice = line_after(&stdout, &format!("--backend {backend} opens:"));
        assert!(choice.starts_with("none (") && choice.contains("`no-such-adapter` matches no adapter; found:"), "{choice}");
    }
}
