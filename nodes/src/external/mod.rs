//! Node kinds that run methods from outside the engine: [`command`] runs an external program
//! over files in the exchange formats of [`formats`] (one per value type).

use bssrdf_api::Registry;

pub mod command;
pub mod formats;

pub fn register(registry: &mut Registry) {
    registry.register(command::CommandNode);
}
