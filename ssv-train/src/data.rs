//! Image-folder dataset with prefetching loader.
// Placeholder until the data module lands.
#[derive(Debug, thiserror::Error)]
#[error("data")]
pub struct DataError;
