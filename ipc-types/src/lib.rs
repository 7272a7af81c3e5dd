//! The shared-memory message types and service names of tspose: the public contract between
//! processes and languages. Service names are `tspose/<instance>/<topic>`.

/// Topics of one pipeline instance.
pub const TOPICS: [&str; 6] = ["frames", "spot", "tilt", "station", "pose", "truth"];

/// The iceoryx2 service name of a topic of an instance.
pub fn service_name(instance: &str, topic: &str) -> String {
    format!("tspose/{instance}/{topic}")
}

#[cfg(test)]
mod tests {
    #[test]
    fn names() {
        assert_eq!(super::service_name("demo", "pose"), "tspose/demo/pose");
    }
}
