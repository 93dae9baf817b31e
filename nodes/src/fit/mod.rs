//! Node kinds of the `fit` stage: what comes after the linear solve.
//!
//! - [`anneal_hermite`]: the paper's smoothing (Eq. 10), a monotone piecewise cubic Hermite
//!   curve found by simulated annealing.
//! - [`scale_profile`]: the size change of Eq. 11.
//! - [`profile_to_mm`]: a profile in object widths (or mm) expressed in mm, given its size.
//! - [`dipole_fit`]: the validation fit of the classical dipole (Section 3, "Validation").
//! - [`profile_error`]: the error measure of Table 1 against a reference profile.

use bssrdf_api::Registry;

pub mod anneal_hermite;
pub mod dipole_fit;
pub mod profile_error;
pub mod profile_to_mm;
pub mod scale_profile;

pub fn register(registry: &mut Registry) {
    registry.register(anneal_hermite::AnnealHermite);
    registry.register(scale_profile::ScaleProfile);
    registry.register(dipole_fit::DipoleFit);
    registry.register(profile_error::ProfileError);
    registry.register(profile_to_mm::ProfileToMm);
}

/// The name of channel `c` in messages.
pub(crate) fn channel_name(c: usize) -> String {
    match c {
        0 => "0 (R)".into(),
        1 => "1 (G)".into(),
        2 => "2 (B)".into(),
        _ => c.to_string(),
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    use std::collections::BTreeMap;
    use std::sync::Arc;

    use bssrdf_api::node::Outputs;
    use bssrdf_api::{Node, NodeError, Params, RunContext, Value};

    /// The node's declared defaults with `overrides` on top.
    pub fn params(node: &dyn Node, overrides: &[(&str, ron::Value)]) -> Params {
        let mut values: BTreeMap<String, ron::Value> =
            node.params().into_iter().map(|p| (p.name.to_string(), p.default)).collect();
        for (k, v) in overrides {
            assert!(values.contains_key(*k), "`{k}` is not a parameter of {}", node.kind());
            values.insert(k.to_string(), v.clone());
        }
        Params { values }
    }

    pub fn int(x: i64) -> ron::Value {
        ron::Value::Number(x.into())
    }

    pub fn float(x: f64) -> ron::Value {
        ron::Value::Number(x.into())
    }

    /// Run `node` the way the engine does: check the parameters, then run.
    pub fn run(
        node: &dyn Node,
        overrides: &[(&str, ron::Value)],
        inputs: Vec<(&str, Value)>,
    ) -> Result<Outputs, NodeError> {
        run_warned(node, overrides, inputs).map(|(out, _)| out)
    }

    /// [`run`], and the warnings the node reported.
    pub fn run_warned(
        node: &dyn Node,
        overrides: &[(&str, ron::Value)],
        inputs: Vec<(&str, Value)>,
    ) -> Result<(Outputs, Vec<String>), NodeError> {
        let params = params(node, overrides);
        node.check_params(&params)?;
        let inputs: BTreeMap<String, Arc<Value>> =
            inputs.into_iter().map(|(k, v)| (k.to_string(), Arc::new(v))).collect();
        let ctx = RunContext::new("test", &params, &inputs);
        let out = node.run(&ctx)?;
        Ok((out, ctx.into_warnings()))
    }

    #[test]
    fn every_fit_kind_declares_its_defaults_consistently() {
        let mut registry = bssrdf_api::Registry::new();
        super::register(&mut registry);
        for node in registry.kinds() {
            let params = params(node.as_ref(), &[]);
            node.check_params(&params).unwrap_or_else(|e| panic!("{}: defaults rejected: {e}", node.kind()));
            for p in node.params() {
                assert_eq!(p.ty.check(&p.default).as_ref(), Ok(&p.default), "{}.{}", node.kind(), p.name);
            }
            assert!(node.version() >= 1, "{}: versions start at 1", node.kind());
            assert!(!node.doc().is_empty());
        }
        assert_eq!(
            registry.names().collect::<Vec<_>>(),
            ["anneal_hermite", "dipole_fit", "profile_error", "profile_to_mm", "scale_profile"]
        );
    }
}
