//! Self-supervised training of SSV (paper Sections 3-4, supplementary B). Work in progress: see issue 3.
