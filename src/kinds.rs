//! The stage kinds this binary runs: one line per kind, each defined beside
//! its algorithm; and their descriptions, made from the kinds themselves
//! (ports, and each parameter's doc comment) for `magpipe kinds` and the
//! README's table, so that neither can say what the code does not do.

use magpipe_pipeline::kind::{ParamDoc, Registry, StageKind};

pub static KINDS: Registry = Registry::new(&[
    &magpipe_twin::stage::KIND,
    &magpipe_acquisition::acquire::NAV,
    &magpipe_georeference::stage::NAVIGATION,
    &magpipe_pipeline::kinds::test_signal::KIND,
    &magpipe_acquisition::replay::KIND,
    &magpipe_acquisition::acquire::KIND,
    &magpipe_pipeline::kinds::passthrough::KIND,
    &magpipe_precal::stage::KIND,
    &magpipe_base_locator::stage::KIND,
    &magpipe_relative_pose::stage::KIND,
    &magpipe_correction::stage::KIND,
    &magpipe_georeference::stage::GEOREFERENCE,
    &magpipe_georeference::stage::TARGETS,
    &magpipe_grid::stage::KIND,
    &magpipe_locate::stage::KIND,
    #[cfg(feature = "zenoh")]
    &magpipe_zenoh::PUBLISH,
    #[cfg(feature = "zenoh")]
    &magpipe_zenoh::SUBSCRIBE,
]);

/// What a `custom` stage is, for both listings.
const CUSTOM: &str = "your program, built on `magpipe_pipeline::custom`, on frames of any type (`input_type`, `output_type`: `raw_frame` (default), `precalibrated_frame`, `corrected_frame`, `target_frame`, `truth_frame`, or a solution row type)";

/// The kind's inputs: `port` (`frame_type`) each, or what a source is.
fn inputs(kind: &dyn StageKind) -> String {
    let ports = kind.ports();
    if ports.inputs.is_empty() {
        return "(a source)".into();
    }
    let names: Vec<String> = ports
        .inputs
        .iter()
        .map(|p| {
            let t = if ports.any_type {
                "any: `input_type`".to_string()
            } else {
                format!("`{}`", p.frame_type.schema_name())
            };
            format!("`{}` ({t})", p.name)
        })
        .collect();
    names.join(", ")
}

/// The kind's outputs, in order (how many it needs, when not all).
fn outputs(kind: &dyn StageKind) -> String {
    let ports = kind.ports();
    if ports.outputs.is_empty() {
        return "(a sink)".into();
    }
    if ports.any_type {
        return "any: `output_type`".into();
    }
    let names: Vec<String> = ports.outputs.iter().map(|t| format!("`{}`", t.schema_name())).collect();
    let least = match ports.min_outputs {
        n if n >= ports.outputs.len() => String::new(),
        0 => " (each optional)".to_string(),
        1 => " (the first needed, the rest optional)".to_string(),
        n => format!(" (the first {n} needed, the rest optional)"),
    };
    format!("{}{least}", names.join(", "))
}

/// One parameter: `key` (optional; one of …): its doc comment.
fn param(p: &ParamDoc) -> String {
    let mut notes = Vec::new();
    if !p.required {
        notes.push("optional".to_string());
    }
    if !p.choices.is_empty() {
        notes.push(format!("one of {}", p.choices.iter().map(|c| format!("`{c}`")).collect::<Vec<_>>().join(", ")));
    }
    let notes = if notes.is_empty() { String::new() } else { format!(" ({})", notes.join("; ")) };
    format!("`{}`{notes}: {}", p.key, p.doc)
}

/// `magpipe kinds`: every kind with its ports and parameters.
pub fn listing() -> String {
    let mut out = String::new();
    for k in KINDS.kinds() {
        out += &format!("{}\n  {}\n  in: {}\n  out: {}\n", k.name(), k.description(), inputs(*k), outputs(*k));
        let params = k.param_docs();
        if params.is_empty() {
            out += "  params: none\n";
        } else {
            out += "  params:\n";
            for p in &params {
                out += &format!("    {}\n", param(p));
            }
        }
        out += "\n";
    }
    out +=
        &format!("custom\n  {CUSTOM}\n  params: `command` (the program, relative to the pipeline file) and your own\n");
    out
}

/// The README's table of kinds (`magpipe kinds --markdown`).
pub fn markdown_table() -> String {
    let cell = |s: String| s.replace('|', "\\|");
    let mut out = String::from("| kind | what it does | inputs → outputs | params |\n|---|---|---|---|\n");
    for k in KINDS.kinds() {
        // One cell: the parameters' sentences without their full stops, between semicolons.
        let params: Vec<String> = k.param_docs().iter().map(|p| param(p).trim_end_matches('.').to_string()).collect();
        let params = if params.is_empty() { vec!["none".to_string()] } else { params };
        out += &format!(
            "| `{}` | {} | {} → {} | {} |\n",
            k.name(),
            cell(k.description().to_string()),
            cell(inputs(*k)),
            cell(outputs(*k)),
            cell(params.join("; "))
        );
    }
    out += &format!("| `custom` | {} | any → any | `command` and your own |\n", cell(CUSTOM.to_string()));
    out
}
