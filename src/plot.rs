//! Pictures: histogram images, plots.
