//! The fleet view (filled in below).
