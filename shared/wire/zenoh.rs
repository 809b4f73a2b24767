//! What crosses a machine boundary: the Zenoh key expressions of the stack's topics, the
//! endpoints, and the one way every Zenoh session of finstack is configured (the bridge
//! `fin-bridge` listening beside the stack; `finstack top|record|swap --connect` elsewhere).
//!
//! **Keys.** Fin `<id>`'s topic `<topic>` (`state`, `command`, `valve`, `telemetry`,
//! `control`, `control_reply`) is `<ns>/fin/<id>/<topic>`; a core's stall sentinel is
//! `<ns>/host/<core>/stall`; the bridge's own counters are `<ns>/bridge/status`. The namespace
//! defaults to [`DEFAULT_NAMESPACE`] (`finstack`). The payload of a sample is its JSON, byte for
//! byte the message the recording holds for it ([`crate::encoding::encode_json`]).
//!
//! **Security defaults.** Explicit endpoints only: the bridge listens on the one endpoint it is
//! given and connects nowhere; a remote tool connects to the one endpoint it is given and
//! listens nowhere. Multicast and gossip scouting are off, so nothing is sent to an address
//! nobody named. A `tls/…` endpoint needs the certificates in a Zenoh config file
//! (`--zenoh-config`, JSON5, the keys of Zenoh's `transport.link.tls`), mTLS with
//! `enable_mtls: true` there; that file is the base the settings above are applied over.

use std::path::Path;

/// The key prefix when no namespace is given.
pub const DEFAULT_NAMESPACE: &str = "finstack";

/// Why a Zenoh endpoint, namespace, key or session failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ZenohError {
    /// The endpoint is not `<tcp|tls>/<host>:<port>`.
    #[error("endpoint {value:?}: {rule}")]
    Endpoint {
        /// What was given.
        value: String,
        /// The rule it broke.
        rule: &'static str,
    },
    /// The namespace is not a plain Zenoh key prefix.
    #[error("namespace {value:?}: must be one or more `/`-separated chunks of letters, digits, `_`, `-` or `.` (no wildcards, no leading or trailing `/`)")]
    Namespace {
        /// What was given.
        value: String,
    },
    /// The Zenoh config file could not be read or a setting was refused.
    #[error("zenoh config{}: {detail}", path.as_ref().map(|p| format!(" {p}")).unwrap_or_default())]
    Config {
        /// The file, when it was the file.
        path: Option<String>,
        /// Zenoh's message.
        detail: String,
    },
    /// Opening the session or declaring a publisher, subscriber or queryable failed.
    #[error("zenoh: {op}: {detail}")]
    Session {
        /// What was being done.
        op: &'static str,
        /// Zenoh's message.
        detail: String,
    },
}

/// A Zenoh endpoint finstack accepts: `tcp/<host>:<port>` or `tls/<host>:<port>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint(String);

impl std::str::FromStr for Endpoint {
    type Err = ZenohError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |rule| ZenohError::Endpoint { value: s.to_string(), rule };
        let (proto, addr) = s.split_once('/').ok_or(bad("must be <tcp|tls>/<host>:<port>, e.g. tcp/127.0.0.1:7447"))?;
        if !matches!(proto, "tcp" | "tls") {
            return Err(bad("the protocol must be tcp or tls"));
        }
        let addr = addr.split('#').next().unwrap_or_default();
        let (host, port) = addr.rsplit_once(':').ok_or(bad("must name a port: <tcp|tls>/<host>:<port>"))?;
        if host.is_empty() {
            return Err(bad("must name a host (an address to listen on or connect to)"));
        }
        match port.parse::<u16>() {
            Ok(p) if p > 0 => Ok(Self(s.to_string())),
            _ => Err(bad("the port must be 1..=65535")),
        }
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The key space of one stack: `<namespace>/fin/<id>/<topic>` and `<namespace>/host/<core>/<topic>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    namespace: String,
}

impl Default for Keys {
    fn default() -> Self {
        Self { namespace: DEFAULT_NAMESPACE.to_string() }
    }
}

/// A key of the stack's space, taken apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParsedKey<'a> {
    /// `fin` or `host`.
    pub scope: &'a str,
    /// The fin's id, or the core.
    pub id: u32,
    /// The topic.
    pub topic: &'a str,
}

impl Keys {
    /// The key space under `namespace` (checked: plain chunks, no wildcards).
    pub fn new(namespace: &str) -> Result<Self, ZenohError> {
        let ok_chunk = |c: &str| !c.is_empty() && c.chars().all(|ch| ch.is_ascii_alphanumeric() || "_-.".contains(ch));
        if namespace.is_empty() || !namespace.split('/').all(ok_chunk) {
            return Err(ZenohError::Namespace { value: namespace.to_string() });
        }
        Ok(Self { namespace: namespace.to_string() })
    }

    /// The namespace.
    pub fn namespace(&self) -> &str {
        &self.namespace
    }

    /// `<ns>/fin/<id>/<topic>`.
    pub fn fin(&self, id: u32, topic: &str) -> String {
        format!("{}/fin/{id}/{topic}", self.namespace)
    }

    /// `<ns>/host/<core>/<topic>`.
    pub fn host(&self, core: u32, topic: &str) -> String {
        format!("{}/host/{core}/{topic}", self.namespace)
    }

    /// `<ns>/fin/*/<topic>`: one topic of every fin.
    pub fn every_fin(&self, topic: &str) -> String {
        format!("{}/fin/*/{topic}", self.namespace)
    }

    /// `<ns>/**`: everything of this stack.
    pub fn all(&self) -> String {
        format!("{}/**", self.namespace)
    }

    /// `<ns>/bridge/status`: the bridge's counters, once a second.
    pub fn status(&self) -> String {
        format!("{}/bridge/status", self.namespace)
    }

    /// Takes a key of this space apart (`None` for a key outside it, or the bridge's own).
    pub fn parse<'a>(&self, key: &'a str) -> Option<ParsedKey<'a>> {
        let rest = key.strip_prefix(self.namespace.as_str())?.strip_prefix('/')?;
        let mut parts = rest.split('/');
        let (scope, id, topic) = (parts.next()?, parts.next()?, parts.next()?);
        if parts.next().is_some() || !matches!(scope, "fin" | "host") {
            return None;
        }
        Some(ParsedKey { scope, id: id.parse().ok()?, topic })
    }
}

/// Which side of the link a session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The bridge: listens on the endpoint, connects nowhere.
    Listen,
    /// A remote tool: connects to the endpoint (retrying while it is not there), listens nowhere.
    Connect,
}

/// The Zenoh config of a finstack session: `base` (a JSON5 file, for TLS certificates) or
/// Zenoh's defaults, then peer mode, the one endpoint on `side`, the other side empty, and
/// multicast and gossip scouting off unless `scouting` (the bridge's `--zenoh-scouting`).
pub fn session_config(
    side: Side,
    endpoint: &Endpoint,
    base: Option<&Path>,
    scouting: bool,
) -> Result<zenoh::Config, ZenohError> {
    let mut cfg = match base {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| ZenohError::Config { path: Some(p.display().to_string()), detail: e.to_string() })?,
        None => zenoh::Config::default(),
    };
    let ep = serde_json::to_string(&[endpoint.to_string()]).expect("strings serialise");
    let mut set = |key: &str, value: &str| {
        cfg.insert_json5(key, value)
            .map_err(|e| ZenohError::Config { path: None, detail: format!("{key} = {value}: {e}") })
    };
    set("mode", "\"peer\"")?;
    match side {
        Side::Listen => {
            set("listen/endpoints", &ep)?;
            set("connect/endpoints", "[]")?;
        }
        Side::Connect => {
            set("connect/endpoints", &ep)?;
            set("listen/endpoints", "[]")?;
            // Keep trying while the bridge is not (yet, or again) there; never give up.
            set("connect/timeout_ms", "-1")?;
            set("connect/exit_on_failure", "false")?;
            // and find a restarted bridge within a second or so
            set("connect/retry", "{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 1.5 }")?;
        }
    }
    let on = if scouting { "true" } else { "false" };
    set("scouting/multicast/enabled", on)?;
    set("scouting/gossip/enabled", on)?;
    Ok(cfg)
}

/// Opens a session with [`session_config`].
pub fn open_session(
    side: Side,
    endpoint: &Endpoint,
    base: Option<&Path>,
    scouting: bool,
) -> Result<zenoh::Session, ZenohError> {
    use zenoh::Wait;
    let cfg = session_config(side, endpoint, base, scouting)?;
    zenoh::open(cfg).wait().map_err(|e| ZenohError::Session { op: "open the session", detail: e.to_string() })
}

/// A Zenoh error as [`ZenohError::Session`] for `op`.
pub fn session_err(op: &'static str) -> impl FnOnce(zenoh::Error) -> ZenohError {
    move |e| ZenohError::Session { op, detail: e.to_string() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_and_keys() {
        assert!("tcp/127.0.0.1:7447".parse::<Endpoint>().is_ok());
        assert!("tls/[::1]:7447".parse::<Endpoint>().is_ok());
        for bad in ["udp/1.2.3.4:1", "tcp/1.2.3.4", "tcp/:7447", "tcp/h:0", "127.0.0.1:7447"] {
            assert!(bad.parse::<Endpoint>().is_err(), "{bad}");
        }
        let k = Keys::new("lab/rig2").unwrap();
        assert_eq!(k.fin(3, "telemetry"), "lab/rig2/fin/3/telemetry");
        assert_eq!(k.parse("lab/rig2/host/1/stall"), Some(ParsedKey { scope: "host", id: 1, topic: "stall" }));
        assert_eq!(k.parse("lab/rig2/bridge/status"), None);
        assert_eq!(k.parse("finstack/fin/0/state"), None);
        for bad in ["", "a/*", "a//b", "/a", "a/", "a b"] {
            assert!(Keys::new(bad).is_err(), "{bad}");
        }
    }
}
