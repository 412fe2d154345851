//! boxpush-actor: placeholder crate, filled by later issues.
