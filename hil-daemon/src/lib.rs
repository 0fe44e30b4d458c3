#![deny(missing_docs)]
//! stub
