//! SinD-format signalized-intersection generator (see issue 3).
