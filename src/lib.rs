pub mod bench;
pub mod data;
pub mod eval;
pub mod model;
pub mod server;
pub mod summary;
pub mod train;
pub mod viz;
mod viz_font;
