//! `tspose montecarlo`: the paper's figs 6 and 7, CSV on stdout, deterministic per seed.

use std::process::Command;

fn montecarlo(args: &[&str]) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("montecarlo")
        .args(args)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    (
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

fn column(csv: &str, i: usize) -> Vec<f64> {
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').nth(i).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn spot_noise_matches_fig_7() {
    let (csv, stderr) = montecarlo(&[
        "spot",
        "--sigma-px",
        "0.1:1:0.1",
        "--trials",
        "20000",
        "--seed",
        "4",
    ]);
    assert!(csv.starts_with("sigma_px,yaw_sigma_deg\n"));
    let sigma = column(&csv, 0);
    let yaw = column(&csv, 1);
    assert_eq!(sigma.len(), 10);
    assert_eq!(sigma[2], 0.3, "list values print as typed");
    let model = (1.0f64 / (25e-3 / 5.3e-6)).to_degrees(); // σ_yaw / σ_px
    for (s, y) in sigma.iter().zip(&yaw) {
        assert!((y / (s * model) - 1.0).abs() < 0.05, "σ {s}: yaw σ {y}");
    }
    let at_half = yaw[4];
    assert!((at_half / 0.0061 - 1.0).abs() < 0.05, "{at_half}");
    assert!(stderr.contains("0 failed"), "{stderr}");
}

#[test]
fn inclinometer_noise_matches_fig_6() {
    let (csv, _) = montecarlo(&[
        "inclinometer",
        "--pitch-deg",
        "-15:15:15",
        "--roll-deg",
        "-15,0,15",
        "--sigma-deg",
        "0.005",
        "--trials",
        "20000",
    ]);
    assert!(csv.starts_with("roll_deg,pitch_deg,yaw_sigma_deg\n"));
    let (roll, pitch, yaw) = (column(&csv, 0), column(&csv, 1), column(&csv, 2));
    assert_eq!(yaw.len(), 9);
    for i in 0..9 {
        if pitch[i] == 0.0 {
            assert!(yaw[i] < 1e-5, "pitch 0, roll {}: {}", roll[i], yaw[i]);
        } else if roll[i] == 0.0 {
            assert!(
                (yaw[i] / 0.00133 - 1.0).abs() < 0.10,
                "pitch {}: {}",
                pitch[i],
                yaw[i]
            );
        }
    }
}

#[test]
fn same_seed_same_output_and_svg_plots() {
    let dir = std::env::temp_dir().join(format!("tspose-mc-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let svg = dir.join("fig7.svg");
    let svg_arg = svg.to_str().unwrap();
    let a = montecarlo(&[
        "spot",
        "--sigma-px",
        "0.2,0.4",
        "--trials",
        "300",
        "--seed",
        "9",
        "--plot",
        svg_arg,
    ])
    .0;
    let b = montecarlo(&["spot", "--sigma-px", "0.2,0.4", "--trials", "300", "--seed", "9"]).0;
    assert_eq!(a, b);
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    let heat = dir.join("fig6.svg");
    montecarlo(&[
        "inclinometer",
        "--pitch-deg",
        "-2:2:1",
        "--roll-deg",
        "0:2:1",
        "--trials",
        "50",
        "--plot",
        heat.to_str().unwrap(),
    ]);
    assert!(std::fs::read_to_string(&heat).unwrap().contains("fig 6"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_lists_are_errors() {
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["montecarlo", "spot", "--sigma-px", "0.5,x"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sigma-px"));
}
