//! Elliptical transfer functions (ETFs) and their analytic segment integrals.
