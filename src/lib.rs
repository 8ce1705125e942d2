pub mod data;
pub mod model;
pub mod server;
pub mod summary;
