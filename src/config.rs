//! graspd.toml: parsed strictly, validated into typed values.
