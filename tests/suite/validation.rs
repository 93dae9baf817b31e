//! `bssrdf check`: every problem at once, each naming its culprit with line and column.

use bssrdf::session::SessionError;

use super::support::Scratch;

fn problems(graph: &str, sets: &[&str], swaps: &[&str]) -> String {
    let s = Scratch::with_graph(graph);
    match s.session().plan(&s.request(sets, swaps)) {
        Ok(_) => panic!("graph should be invalid:\n{graph}"),
        Err(e @ (SessionError::Invalid(_) | SessionError::Usage(_))) => e.to_string(),
        Err(e) => panic!("unexpected error kind: {e}"),
    }
}

#[test]
fn ron_syntax_errors_have_line_and_column() {
    let text = problems("(\n  nodes: [\n    (id: \"a\", kind: \"number\",, ),\n  ],\n)", &[], &[]);
    assert!(text.contains("graph.ron:3:"), "{text}");
    assert!(text.contains("RON syntax"), "{text}");
}

#[test]
fn every_problem_is_reported_at_once_with_positions() {
    let graph = r#"(
    nodes: [
        (id: "a", kind: "number", params: (value: "high", colour: 1)),
        (id: "a", kind: "number"),
        (id: "s", kind: "ad"),
        (id: "t", kind: "add", params: (count: 0), inputs: (a: "ghost.value", c: "a.value")),
        (id: "u", kind: "add", inputs: (a: "a.nope")),
        (id: "v", kind: "describe", inputs: (value: "w.record")),
        (id: "w", kind: "describe", inputs: (value: "v.record")),
        (id: "x", kind: "times_ten"),
    ],
)"#;
    let text = problems(graph, &[], &[]);
    let expect = [
        ("graph.ron:3:44: error: node `a`: parameter `value`: expected a float, found string \"high\"", "wrong type"),
        ("graph.ron:3:59: error: node `a`: unknown parameter `colour`", "unknown parameter"),
        ("graph.ron:4:10: error: duplicate node id `a`", "duplicate id"),
        ("graph.ron:5:19: error: node `s`: unknown kind `ad` (did you mean `add`?)", "unknown kind"),
        ("node `t` (add): parameter `count`: must be at least 1", "check_params"),
        ("node `t`: input `a` refers to `ghost.value`, but there is no node `ghost`", "dangling node"),
        ("node `t`: kind `add` has no input `c`; its inputs are: a, b", "unknown input port"),
        ("node `u`: input `a`: node `a` (number) has no output `nope`; its outputs are: value", "unknown output port"),
        ("node `v`: input `value` expects scalar but `w.record` is record", "type mismatch"),
        ("node `x` (times_ten): required input `x` (scalar) is not connected", "missing input"),
    ];
    for (needle, what) in expect {
        assert!(text.contains(needle), "{what}: missing `{needle}` in\n{text}");
    }
    assert!(text.lines().all(|l| l.contains("graph.ron:")), "every line names the file:\n{text}");
}

#[test]
fn cycles_name_their_nodes() {
    let graph = r#"(nodes: [
        (id: "p", kind: "add", inputs: (a: "q.sum")),
        (id: "q", kind: "add", inputs: (a: "r.sum")),
        (id: "r", kind: "add", inputs: (a: "p.sum")),
        (id: "self", kind: "add", inputs: (a: "self.sum")),
    ])"#;
    let text = problems(graph, &[], &[]);
    assert!(text.contains("cycle between nodes `p`, `q`, `r`"), "{text}");
    assert!(text.contains("cycle between nodes `self`"), "{text}");
}

#[test]
fn overrides_name_what_they_got_wrong() {
    let graph = r#"(nodes: [(id: "a", kind: "number"), (id: "t", kind: "times_ten", inputs: (x: "a.value"))])"#;
    assert!(problems(graph, &["nobody.value=1"], &[]).contains("--set nobody.value=1: graph"));
    assert!(problems(graph, &["a.value=abc"], &[])
        .contains("node `a`: parameter `value` (from --set a.value=abc): expected a float, got `abc`"));
    assert!(problems(graph, &["a.valu=3"], &[])
        .contains("unknown parameter `valu` (from --set a.valu=3) for kind `number` (did you mean `value`?)"));
    assert!(problems(graph, &[], &["t=times_thousand"]).contains("unknown kind `times_thousand`"));
    assert!(problems(graph, &["a"], &[]).contains("expected NODE.PARAM=VALUE"));
}

#[test]
fn a_missing_graph_file_is_named() {
    let s = Scratch::with_graph("()");
    let request = s.session().request(s.path("nope.ron"), &[], &[]);
    let text = s.session().plan(&request).err().unwrap().to_string();
    assert!(text.contains("nope.ron") && text.contains("cannot read graph file"), "{text}");
}
