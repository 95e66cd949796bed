//! kigan-bench as a library: the parts the integration tests run too (the fuzz
//! harness), so that CI and `kigan-bench fuzz` exercise one implementation, and the
//! machine facts every bench report states.

pub mod fuzz;
pub mod machine;
