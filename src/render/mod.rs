//! Ray casting of ETF-classified volumes (SPEC §4–5).
