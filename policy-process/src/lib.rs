//! Policies, observation normalizer, action filter and parameter blobs.
