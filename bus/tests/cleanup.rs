//! Clean shutdown leaves nothing behind. Its own test binary: cargo runs test binaries one at a
//! time, so no other test creates or removes iceoryx2 resources while this one looks.

use bus::msg::ActuatorCmd;
use bus::port::Node;
use bus::topic::{ACTUATOR_CMD, MEASUREMENT};

/// Every file of iceoryx2 under its root and in /dev/shm.
fn iceoryx2_files() -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![std::path::PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = stack.pop() {
        if let Ok(rd) = std::fs::read_dir(&d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() { stack.push(p) } else { out.push(p.display().to_string()) }
            }
        }
    }
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        out.extend(rd.flatten().map(|e| e.path().display().to_string()).filter(|p| p.contains("iox2")));
    }
    out
}

#[test]
fn dropping_the_ports_and_nodes_leaves_only_iceoryx2_s_global_management_file() {
    let id = format!("test-clean-{}", std::process::id());
    // Other users of iceoryx2 on the machine (a stack that runs, a dead node not yet cleaned)
    // have files of their own: only what appears with this test's ports counts.
    let before = iceoryx2_files();
    let during = {
        let n = Node::new("clean", &id).unwrap();
        let sub = n.subscriber(&ACTUATOR_CMD).unwrap();
        let mut publ = n.publisher(&ACTUATOR_CMD).unwrap();
        let _m = n.subscriber(&MEASUREMENT).unwrap();
        publ.send(ActuatorCmd { throttle: 0.5, ..Default::default() }).unwrap();
        sub.drain(|_| {}).unwrap();
        iceoryx2_files()
    };
    let created: Vec<&String> = during.iter().filter(|f| !f.ends_with(".global_mgmt") && !before.contains(f)).collect();
    assert!(!created.is_empty(), "the ports created no resources: {during:?}");
    let after = iceoryx2_files();
    let left: Vec<&&String> = created.iter().filter(|f| after.contains(f)).collect();
    assert!(left.is_empty(), "left behind after a clean drop: {left:?}");
}
