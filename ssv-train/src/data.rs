//! Image-folder dataset with prefetching loader.
