//! Foreign interfaces: the C ABI ([`capi`], declared in `include/<problem name>.h`) and the
//! extern declarations of the CasADi-generated kernels (`casadi`, rendered for the symbol
//! prefix; private).

pub mod capi;
pub(crate) mod casadi;
