//! Config (being written)
