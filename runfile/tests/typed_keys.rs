//! The run file's typed keys (`node`'s fault and inject types, the ones the processes take): the
//! TOML they read is the TOML they write, by name, and one `validate()` reports every problem of a
//! file at once.

use node::inject::Topic;
use node::role::Role;
use runfile::RunConfig;

const PLAN: &str = r#"scenario = "hover"

[inject]
input_delay_cycles = 1

[inject.transport_delay_us]
reference = 5
actuator_cmd = 200
measurement = 0

[[inject.stall]]
stage = "mpc-outer"
us = 3000
from_cycle = 20
cycles = 4

[[inject.stall]]
stage = "estimator"
us = 10
from_cycle = 7

[[fault]]
kind = "stop"
target = "estimator"
at = 1.5
duration = 0.2

[[fault]]
kind = "mismatch"
target = "plant"
at = 2
"#;

/// The lines of the tables named `name` (`[name]`, `[name.x]`, `[[name]]`) of a TOML text.
fn section(text: &str, name: &str) -> String {
    let mut inside = false;
    let mut out = String::new();
    for l in text.lines() {
        if l.starts_with('[') {
            let header = l.trim_matches(|c| c == '[' || c == ']');
            inside = header == name || header.starts_with(&format!("{name}."));
        }
        if inside {
            out.push_str(l);
            out.push('\n');
        }
    }
    out
}

#[test]
fn fault_targets_stall_stages_and_delay_topics_are_typed_and_written_by_name() {
    let cfg: RunConfig = toml::from_str(PLAN).unwrap();
    assert_eq!(cfg.fault[0].target, Role::Estimator);
    assert_eq!(cfg.fault[1].target, Role::Plant);
    assert_eq!(cfg.inject.stall[0].stage, Role::MpcOuter);
    assert_eq!(cfg.inject.stall[1].cycles, 1, "the default count");
    assert_eq!(cfg.inject.transport_delay(Topic::ActuatorCmd), Some(std::time::Duration::from_micros(200)));
    assert_eq!(cfg.inject.transport_delay(Topic::Measurement), None, "0 µs is no delay");
    cfg.validate().unwrap();

    // The sections are written with the names of the processes and topics, as they were read.
    let typed = toml::to_string(&cfg).unwrap();
    let (inject, fault) = (section(&typed, "inject"), section(&typed, "fault"));
    for line in ["input_delay_cycles = 1", "reference = 5", "actuator_cmd = 200", "stage = \"mpc-outer\"", "cycles = 4"]
    {
        assert!(inject.lines().any(|l| l == line), "`{line}` not in:\n{inject}");
    }
    for line in ["kind = \"stop\"", "target = \"estimator\"", "target = \"plant\"", "duration = 0.2"] {
        assert!(fault.lines().any(|l| l == line), "`{line}` not in:\n{fault}");
    }
    // And it reads back unchanged.
    assert_eq!(toml::from_str::<RunConfig>(&typed).unwrap(), cfg);
}

#[test]
fn a_name_that_is_not_a_process_or_a_topic_is_refused_naming_its_key_and_the_choices() {
    for (body, expect) in [
        (
            "[[fault]]\nkind = \"kill\"\ntarget = \"autopilot\"\nat = 1.0\n",
            &["`fault[0].target` = `autopilot`", "mpc-inner"][..],
        ),
        (
            "[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nat = 1.0\n[[fault]]\nkind = \"stop\"\ntarget = \"gps\"\nat = 1.0\n",
            &["`fault[1].target` = `gps`", "plant, estimator, mpc-outer, mpc-inner"],
        ),
        (
            "[[inject.stall]]\nstage = \"gps\"\nus = 5\nfrom_cycle = 1\n",
            &["`inject.stall[0].stage` = `gps`", "mpc-outer"],
        ),
        ("[inject.transport_delay_us]\nthrust = 5\n", &["`inject.transport_delay_us.thrust`", "actuator_cmd"]),
        ("[[fault]]\nkind = \"kill\"\nat = 1.0\n", &["`fault[0]`", "missing field `target`"]),
    ] {
        let e = toml::from_str::<RunConfig>(&format!("scenario = \"hover\"\n{body}")).unwrap_err().to_string();
        for x in expect {
            assert!(e.contains(x), "`{x}` not in: {e}");
        }
    }
}

#[test]
fn validate_reports_every_problem_of_the_file_at_once() {
    let text = r#"scenario = "hover"
duration_s = 1000.0

[vehicle]
mass_kg = -4.8

[inject]
input_delay_cycles = 500

[[inject.stall]]
stage = "plant"
us = 20000000
from_cycle = 3

[[fault]]
kind = "drop"
target = "plant"
at = -1.0
probability = 1.5

[[fault]]
kind = "mismatch"
target = "mpc-inner"
at = 1.0

[recovery]
late_fraction = 2.0

[outcome]
max_position_error_m = -1.0
"#;
    let cfg: RunConfig = toml::from_str(text).unwrap();
    let problems = cfg.problems();
    let all = problems.join("\n");
    for key in [
        "mass_kg",
        "`inject.input_delay_cycles` = 500",
        "`inject.stall[0].stage` = `plant`",
        "`inject.stall[0].us` = 20000000",
        "`fault[0].at` = -1",
        "`fault[0].probability` = 1.5",
        "`fault[1].target` = `mpc-inner` is invalid for a mismatch fault",
        "`recovery.late_fraction` = 2",
        "`outcome.max_position_error_m` = -1",
        "`duration_s` = 1000",
    ] {
        assert!(all.contains(key), "`{key}` not among the problems:\n{all}");
    }
    assert_eq!(problems.len(), 10, "{all}");
    let e = cfg.validate().unwrap_err().to_string();
    assert_eq!(e, all, "validate() reports them all, one a line");

    let dir = std::env::temp_dir().join(format!("dfuav-runfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("bad.toml");
    std::fs::write(&p, text).unwrap();
    let e = format!("{:#}", RunConfig::from_toml_file(&p).unwrap_err());
    assert!(e.contains(&p.display().to_string()) && e.contains("10 problems"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
