//! The Foxglove layout in the repository (`live/foxglove-layout.json`) plots only what the
//! live view serves: every plotted path names a channel of the recording format and a field
//! of its JSON schema (or the output of the layout's own script), and every panel of the
//! arrangement is configured.

use std::path::Path;

use recording::format;
use serde_json::Value;

fn layout() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("foxglove-layout.json");
    let text = std::fs::read_to_string(&path).expect("the layout file");
    serde_json::from_str(&text).expect("the layout is JSON")
}

/// The panel ids of the arrangement tree.
fn panels(node: &Value, out: &mut Vec<String>) {
    match node {
        Value::String(id) => out.push(id.clone()),
        Value::Object(split) => {
            panels(&split["first"], out);
            panels(&split["second"], out);
        }
        other => panic!("not a layout node: {other}"),
    }
}

#[test]
fn the_layout_plots_fields_of_the_live_channels_and_configures_every_panel() {
    let layout = layout();
    let config = layout["configById"].as_object().expect("configById");
    let mut ids = Vec::new();
    panels(&layout["layout"], &mut ids);
    assert!(ids.len() >= 4, "{ids:?}");
    for id in &ids {
        assert!(config.contains_key(id), "panel {id} has no configuration");
    }
    let scripts: Vec<String> = layout["userNodes"]
        .as_object()
        .expect("userNodes")
        .values()
        .map(|node| node["sourceCode"].as_str().expect("source").to_string())
        .collect();
    let channels = format::channels();
    let mut n_paths = 0;
    for (id, panel) in config {
        let Some(paths) = panel.get("paths") else {
            continue;
        };
        for path in paths.as_array().expect("paths") {
            let value = path["value"].as_str().expect("a path");
            let (topic, field) = value.split_once('.').expect("TOPIC.FIELD");
            let field = field.split('[').next().expect("a field");
            if topic.starts_with("/studio_script/") {
                let declared = format!("export const output = \"{topic}\"");
                let script = scripts
                    .iter()
                    .find(|s| s.contains(&declared))
                    .unwrap_or_else(|| panic!("{id}: no script outputs {topic}"));
                assert!(
                    script.contains(field),
                    "{id}: the script has no field {field}"
                );
                assert!(
                    script.contains("\"/telemetry\""),
                    "{id}: the script reads /telemetry"
                );
            } else {
                let channel = channels
                    .iter()
                    .find(|c| c.topic == topic)
                    .unwrap_or_else(|| panic!("{id}: {topic} is not a live channel"));
                let schema: Value = serde_json::from_slice(&channel.schema).expect("schema");
                assert!(
                    schema["properties"].get(field).is_some(),
                    "{id}: {topic} has no field {field}"
                );
            }
            n_paths += 1;
        }
    }
    assert!(n_paths >= 6, "only {n_paths} plotted paths");
    // The script reads fields that exist.
    let telemetry = channels
        .iter()
        .find(|c| c.topic == format::TOPIC_TELEMETRY)
        .expect("telemetry");
    let schema: Value = serde_json::from_slice(&telemetry.schema).expect("schema");
    assert!(scripts.iter().any(|s| s.contains("position_m")));
    assert!(schema["properties"].get("position_m").is_some());
}
