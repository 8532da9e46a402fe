//! Feature unification only: no code. Its dependency list turns on, for every
//! build of a process crate, the features that the workspace's test build turns
//! on through dev-dependencies, so both compile each dependency once
//! (Cargo.toml of this crate says which and why).
