//! The node API of bssrdf: the vocabulary shared by the engine and every node kind.
//!
//! - [`value`]: the typed values that flow along graph edges (images, masks, surfaces,
//!   light sets, irradiance maps, linear systems, profiles, records, files) and their
//!   [`ValueType`] tags, which the engine uses to type-check connections.
//! - [`param`]: parameter declarations ([`ParamSpec`]) and the merged parameter map a node
//!   decodes into its own typed struct.
//! - [`node`]: the object-safe [`Node`] trait every kind implements, its port declarations,
//!   the run context (with the [`Warning`]s a node reports) and the [`Registry`] the engine
//!   looks kinds up in.
//!
//! This crate knows no particular node and no file format of graphs: the engine knows RON,
//! the nodes know the images and the physics.

pub mod node;
pub mod param;
pub mod profile;
pub mod value;

pub use node::{
    compose_version, Node, NodeError, Outputs, PortSpec, Ports, Progress, ProgressSink, Registry, RunContext, Warning,
};
pub use param::{ParamSpec, ParamType, Params};
pub use profile::{Basis, BasisKind, ChannelProfile, DipoleParams, HermiteCurve, Profile};
pub use value::*;
