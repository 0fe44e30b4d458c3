//! bus (wip)
