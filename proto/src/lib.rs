//! boxpush-proto: placeholder crate, filled by later issues.
