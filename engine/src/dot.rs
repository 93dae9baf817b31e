//! `bssrdf dot`: the graph in Graphviz format, one box per node, edges labelled by ports.

use crate::validate::Plan;

pub fn to_dot(plan: &Plan) -> String {
    let q = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
    let mut s = String::from("digraph bssrdf {\n  rankdir=LR;\n  node [shape=box, fontname=\"Helvetica\"];\n");
    for n in &plan.nodes {
        s.push_str(&format!("  \"{}\" [label=\"{}\\n{}\"];\n", q(&n.id), q(&n.id), q(n.kind.kind())));
    }
    for n in &plan.nodes {
        for (port, (up, up_port)) in &n.inputs {
            s.push_str(&format!(
                "  \"{}\" -> \"{}\" [label=\"{} -> {}\", fontsize=9];\n",
                q(&plan.nodes[*up].id),
                q(&n.id),
                q(up_port),
                q(port)
            ));
        }
    }
    s.push_str("}\n");
    s
}
