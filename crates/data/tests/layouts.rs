//! Integration tests of the data layer, through the public API only: the
//! synthetic writer lays out each real dataset format in a temp dir, the
//! loaders read it back. One test binary (each links burn).

mod common;

mod layouts {
    pub mod blendedmvs;
    pub mod dtu;
    pub mod errors;
    pub mod loading;
    pub mod posed;
    pub mod scene;
    pub mod tartanair;
    pub mod unreal;
}
