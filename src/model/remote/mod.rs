//! `[model] backend = "remote"`: the VCoT query runs on a Triton Inference Server (one GPU
//! server for many cells), spoken to over the KServe Open Inference Protocol v2's gRPC API.
//!
//! One query is one ModelInfer: the working image graspd already builds and the object name go
//! out, the raw model outputs come back ([`wire`]); graspd decodes them with its own rules and
//! everything after the model (box margin, kind check, geometry, arm) stays local. The served
//! model is a model repository made from a model package (`models/triton_repo.py`); its config
//! states the package's id and manifest, which graspd reads before the first query and checks
//! against `[model.remote] package_id`, so a cell never runs on a package it was not set up for.
//!
//! Faults: each refuses the command with one line naming the server and the cause
//! ([`ModelError::Remote`]); nothing is taken from a partial answer. The channel reconnects by
//! itself (tonic), and after a failed call graspd reads the model's config again before the next
//! query, so a server restarted with another package is noticed.

mod proto {
    tonic::include_proto!("inference");
}
pub mod wire;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use image::RgbImage;
use serde::Deserialize;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use super::{prompt, GraspModel, Head, ModelError, QueryOutput};
use proto::grpc_inference_service_client::GrpcInferenceServiceClient;
use wire::{Refusal, Served};

/// `[model.remote]` in graspd.toml.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteSettings {
    /// `grpc://HOST:PORT` (plain) or `grpcs://HOST:PORT` (TLS). Triton's gRPC port is 8001.
    pub url: String,
    /// The model's name in the server's repository (`models/triton_repo.py --name`).
    pub model_name: String,
    /// The package the cell expects (`models/triton_repo.py` prints it): the server refuses a
    /// query for another, and graspd refuses a server that serves another. Absent (command-line
    /// `remote:` models only): whatever the server serves, named in the records.
    #[serde(default)]
    pub package_id: Option<String>,
    /// Most time one query may take, round trip, before it is refused.
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
    /// Most time opening the connection may take.
    #[serde(default = "default_connect_timeout_ms")]
    pub connect_timeout_ms: u64,
    /// PEM CA certificate for `grpcs://` (absent: the system's roots).
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// A file holding the bearer token sent with each call (`authorization: Bearer …`), or a
    /// systemd credential's name (`credential:NAME`, read from `$CREDENTIALS_DIRECTORY`).
    #[serde(default)]
    pub token_file: Option<String>,
    /// Largest answer taken, bytes (a graspd answer is about 1 kB).
    #[serde(default = "default_max_answer_bytes")]
    pub max_answer_bytes: usize,
}

fn default_timeout_ms() -> u64 {
    5000
}
fn default_connect_timeout_ms() -> u64 {
    2000
}
fn default_max_answer_bytes() -> usize {
    64 * 1024
}

impl RemoteSettings {
    /// A command-line model `remote:grpc://HOST:PORT/MODEL[?package_id=ID]`.
    pub fn parse_spec(spec: &str) -> Result<RemoteSettings, String> {
        let rest =
            spec.strip_prefix("remote:").ok_or_else(|| format!("{spec}: a remote model starts with `remote:`"))?;
        let (rest, query) = rest.split_once('?').unwrap_or((rest, ""));
        let scheme_end = rest.find("://").ok_or_else(|| format!("{spec}: expected remote:grpc://HOST:PORT/MODEL"))?;
        let (url, model) = rest[scheme_end + 3..]
            .split_once('/')
            .map(|(host, m)| (format!("{}{host}", &rest[..scheme_end + 3]), m))
            .ok_or_else(|| format!("{spec}: the model's name is missing (remote:grpc://HOST:PORT/MODEL)"))?;
        let mut s = RemoteSettings {
            url,
            model_name: model.to_string(),
            package_id: None,
            timeout_ms: default_timeout_ms(),
            connect_timeout_ms: default_connect_timeout_ms(),
            ca_file: None,
            token_file: None,
            max_answer_bytes: default_max_answer_bytes(),
        };
        for kv in query.split('&').filter(|kv| !kv.is_empty()) {
            match kv.split_once('=') {
                Some(("package_id", v)) => s.package_id = Some(v.to_string()),
                Some(("timeout_ms", v)) => s.timeout_ms = v.parse().map_err(|_| format!("{spec}: timeout_ms={v}"))?,
                _ => return Err(format!("{spec}: unknown option `{kv}` (package_id=, timeout_ms=)")),
            }
        }
        let errs = s.validate();
        match errs.first() {
            Some((field, why)) => Err(format!("{spec}: {field}: {why}")),
            None => Ok(s),
        }
    }

    pub fn validate(&self) -> Vec<(String, String)> {
        let mut errs = Vec::new();
        if let Err(e) = self.http_url() {
            errs.push(("url".into(), e));
        }
        if self.model_name.is_empty() || self.model_name.contains('/') {
            errs.push(("model_name".into(), format!("`{}` is not a model name", self.model_name)));
        }
        if self.package_id.as_ref().is_some_and(|p| p.is_empty()) {
            errs.push(("package_id".into(), "must name the package (models/triton_repo.py prints it)".into()));
        }
        if self.timeout_ms == 0 || self.connect_timeout_ms == 0 {
            errs.push(("timeout_ms".into(), "timeouts must be at least 1 ms".into()));
        }
        if self.max_answer_bytes < 1024 {
            errs.push(("max_answer_bytes".into(), format!("{} is too small for an answer", self.max_answer_bytes)));
        }
        errs
    }

    /// `grpc://` → `http://`, `grpcs://` → `https://` (what tonic dials).
    fn http_url(&self) -> Result<String, String> {
        let (tls, host) = if let Some(h) = self.url.strip_prefix("grpc://") {
            (false, h)
        } else if let Some(h) = self.url.strip_prefix("grpcs://") {
            (true, h)
        } else {
            return Err(format!("`{}`: expected grpc://HOST:PORT or grpcs://HOST:PORT", self.url));
        };
        if host.is_empty() || host.contains('/') {
            return Err(format!("`{}`: expected grpc://HOST:PORT (no path)", self.url));
        }
        Ok(format!("{}://{host}", if tls { "https" } else { "http" }))
    }

    fn read_token(&self) -> Result<Option<MetadataValue<Ascii>>, String> {
        self.read_token_with(std::env::var_os("CREDENTIALS_DIRECTORY"))
    }

    /// `credentials`: systemd's `$CREDENTIALS_DIRECTORY` (set for a unit with `LoadCredential=`).
    fn read_token_with(&self, credentials: Option<std::ffi::OsString>) -> Result<Option<MetadataValue<Ascii>>, String> {
        let Some(t) = &self.token_file else { return Ok(None) };
        let path = match t.strip_prefix("credential:") {
            Some(name) => {
                let dir = credentials.ok_or_else(|| {
                    format!("token_file {t}: $CREDENTIALS_DIRECTORY is not set (LoadCredential= in the unit)")
                })?;
                PathBuf::from(dir).join(name)
            }
            None => PathBuf::from(t),
        };
        let text = std::fs::read_to_string(&path).map_err(|e| format!("token_file {}: {e}", path.display()))?;
        let v = format!("Bearer {}", text.trim());
        v.parse().map(Some).map_err(|_| format!("token_file {}: the token is not printable ASCII", path.display()))
    }
}

/// A VCoT model served by Triton.
pub struct RemoteVcot {
    settings: RemoteSettings,
    /// Declared before the runtime: dropped first, while the runtime still runs its tasks.
    client: GrpcInferenceServiceClient<Channel>,
    endpoint: Endpoint,
    runtime: tokio::runtime::Runtime,
    /// What the served model states, read before the first query and after any failed one.
    served: Option<Served>,
    token: Option<MetadataValue<Ascii>>,
    next_id: u64,
    /// Only the strict rule: the official one reads the decoded text, and the tokenizer is on the server.
    official_decode: bool,
}

impl RemoteVcot {
    /// Sets up the channel without dialling (the first query connects), so that a cell whose
    /// server is down starts and refuses commands until the server is back. [`RemoteVcot::check`]
    /// dials now.
    pub fn new(settings: RemoteSettings) -> Result<RemoteVcot, ModelError> {
        let errs = settings.validate();
        if let Some((field, why)) = errs.first() {
            return Err(ModelError::BadInput(format!("[model.remote] {field}: {why}")));
        }
        let here = |cause: String| ModelError::Remote { server: settings.url.clone(), cause };
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| here(format!("cannot start the client's runtime: {e}")))?;
        let token = settings.read_token().map_err(here)?;
        let url = settings.http_url().map_err(here)?;
        let mut endpoint = Endpoint::from_shared(url.clone())
            .map_err(|e| here(format!("{url}: {e}")))?
            .connect_timeout(Duration::from_millis(settings.connect_timeout_ms))
            .tcp_nodelay(true)
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(5));
        if url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new().with_native_roots();
            if let Some(ca) = &settings.ca_file {
                let pem = std::fs::read(ca).map_err(|e| here(format!("ca_file {}: {e}", ca.display())))?;
                tls = tls.ca_certificate(Certificate::from_pem(pem));
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| here(format!("TLS: {e}")))?;
        }
        let client = Self::client(&runtime, &endpoint, &settings);
        Ok(RemoteVcot { settings, client, endpoint, runtime, served: None, token, next_id: 0, official_decode: false })
    }

    /// A client on a new channel (not dialled yet). Its worker task lives on `runtime`.
    fn client(
        runtime: &tokio::runtime::Runtime,
        endpoint: &Endpoint,
        settings: &RemoteSettings,
    ) -> GrpcInferenceServiceClient<Channel> {
        let _in = runtime.enter();
        GrpcInferenceServiceClient::new(endpoint.connect_lazy())
            .max_decoding_message_size(settings.max_answer_bytes + 4096)
    }

    /// After a failed call: a new channel for the next one (a call cut off mid-flight can leave
    /// the old connection unusable), and the model's config is read again before it.
    fn reset(&mut self) {
        self.served = None;
        self.client = Self::client(&self.runtime, &self.endpoint, &self.settings);
    }

    /// `grpc://HOST:PORT model NAME`, as every message names the server.
    pub fn server(&self) -> String {
        format!("{} model {}", self.settings.url, self.settings.model_name)
    }

    fn fail(&self, cause: impl Into<String>) -> ModelError {
        ModelError::Remote { server: self.server(), cause: cause.into() }
    }

    fn request<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        r.set_timeout(Duration::from_millis(self.settings.timeout_ms));
        if let Some(t) = &self.token {
            r.metadata_mut().insert("authorization", t.clone());
        }
        r
    }

    /// Runs one call with the query's deadline (the server may never answer).
    fn call<T, F>(
        &mut self,
        what: &str,
        f: impl FnOnce(GrpcInferenceServiceClient<Channel>) -> F,
    ) -> Result<T, ModelError>
    where
        F: std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let client = self.client.clone();
        // A backstop behind the request's own deadline (grpc-timeout), which tonic enforces.
        let limit = Duration::from_millis(self.settings.timeout_ms + 250);
        // The timer is made inside the runtime (tokio's timers need its context).
        match self.runtime.block_on(async move { tokio::time::timeout(limit, f(client)).await }) {
            Ok(Ok(r)) => Ok(r.into_inner()),
            Ok(Err(status)) => {
                self.reset();
                Err(self.fail(status_cause(what, &status, &self.settings)))
            }
            Err(_) => {
                self.reset();
                Err(self.fail(format!("{what}: no answer within timeout_ms = {} ms", self.settings.timeout_ms)))
            }
        }
    }

    /// Dials the server and reads what the model serves (readiness, package id, manifest).
    pub fn check(&mut self) -> Result<&Served, ModelError> {
        if self.served.is_none() {
            let name = self.settings.model_name.clone();
            let req = self.request(proto::ModelReadyRequest { name: name.clone(), version: String::new() });
            let ready = self.call("model ready", |mut c| async move { c.model_ready(req).await })?;
            if !ready.ready {
                return Err(
                    self.fail("the model is not ready (still loading, or it failed to load: see the server's log)")
                );
            }
            let req = self.request(proto::ModelConfigRequest { name, version: String::new() });
            let cfg = self.call("model config", |mut c| async move { c.model_config(req).await })?;
            let cfg = cfg.config.ok_or_else(|| self.fail("the server sent no model config"))?;
            let served = Served::from_config(cfg.max_batch_size, &cfg.parameters).map_err(|e| self.fail(e))?;
            if let Some(want) = &self.settings.package_id {
                if want != &served.package_id {
                    return Err(self.fail(format!(
                        "it serves package {}, but [model.remote] package_id is {want} (deploy the package the cell was set up for, or change package_id)",
                        served.package_id
                    )));
                }
            }
            self.served = Some(served);
        }
        Ok(self.served.as_ref().expect("set above"))
    }

    /// Whether the server and the model answer now (their readiness and config, read again).
    pub fn ping(&mut self) -> Result<(), ModelError> {
        self.served = None;
        self.check().map(|_| ())
    }

    /// The package id the server serves (after [`RemoteVcot::check`]).
    pub fn package_id(&self) -> Option<&str> {
        self.served.as_ref().map(|s| s.package_id.as_str())
    }
}

/// One line for a failed call: what failed and gRPC's reason, in words.
fn status_cause(what: &str, s: &tonic::Status, settings: &RemoteSettings) -> String {
    use tonic::Code;
    let msg = s.message().trim();
    match s.code() {
        Code::Unavailable => format!("{what}: server unreachable ({msg})"),
        // tonic's own deadline (the request's grpc-timeout) ends the call as Cancelled.
        Code::DeadlineExceeded | Code::Cancelled if s.code() == Code::DeadlineExceeded || msg.contains("Timeout") => {
            format!("{what}: no answer within timeout_ms = {} ms ({msg})", settings.timeout_ms)
        }
        Code::OutOfRange | Code::ResourceExhausted if msg.contains("message length too large") => {
            format!("{what}: the answer is larger than max_answer_bytes = {} ({msg})", settings.max_answer_bytes)
        }
        Code::NotFound => format!("{what}: not found on the server ({msg})"),
        Code::Unauthenticated | Code::PermissionDenied => format!("{what}: refused the token ({msg})"),
        code => format!("{what}: {code:?}: {msg}"),
    }
}

impl GraspModel for RemoteVcot {
    fn working_size(&self) -> u32 {
        self.served.as_ref().map_or(416, |s| s.manifest.working_size)
    }

    fn head(&self) -> Head {
        self.served.as_ref().map_or(Head::Lm, |s| s.manifest.head)
    }

    fn set_decode_rule(&mut self, rule: super::decode::DecodeRule) {
        self.official_decode = rule == super::decode::DecodeRule::Official;
    }

    fn query(&mut self, working: &RgbImage, object: &str) -> Result<QueryOutput, ModelError> {
        let t0 = Instant::now();
        if self.official_decode {
            return Err(ModelError::BadInput(
                "--decode official reads the decoded text, and a remote model's tokenizer is on its server: use --decode strict".into(),
            ));
        }
        let object = prompt::check_object(object)?;
        let served = self.check()?.clone();
        let size = served.manifest.working_size;
        if working.dimensions() != (size, size) {
            return Err(ModelError::BadInput(format!(
                "working image is {:?}, expected {size}x{size}",
                working.dimensions()
            )));
        }
        self.next_id += 1;
        let package_id = self.settings.package_id.clone().unwrap_or_else(|| served.package_id.clone());
        let msg = wire::infer_request(&self.settings.model_name, self.next_id, &served, working, object, &package_id);
        let req = self.request(msg);
        let resp = self.call("infer", |mut c| async move { c.model_infer(req).await })?;
        let answer = match wire::read_answer(&resp, self.settings.max_answer_bytes) {
            Ok(a) => a,
            Err(e) => {
                self.reset();
                return Err(self.fail(format!("malformed answer: {e}")));
            }
        };
        match wire::to_output(answer, &served, object, t0.elapsed()) {
            Ok(out) => Ok(out),
            Err(Refusal::Model(e)) => Err(e),
            Err(Refusal::Malformed(e)) => {
                self.reset();
                Err(self.fail(format!("malformed answer: {e}")))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Backend, ModelSettings};

    /// The README's cell config for a remote model parses and validates as written.
    #[test]
    fn the_readme_remote_config_is_valid() {
        let readme = include_str!("../../../README.md");
        let at = readme.find("On the cell, `[model]` points at the server").expect("the README's remote section");
        let block = readme[at..].split("```toml\n").nth(1).and_then(|b| b.split("```").next()).expect("its toml block");
        let table: toml::Table = toml::from_str(block).expect("the README's TOML");
        let m: ModelSettings = table["model"].clone().try_into().expect("a [model] table");
        assert_eq!(m.backend, Backend::Remote);
        assert_eq!(m.validate(), Vec::<(String, String)>::new());
        assert_eq!(m.remote.unwrap().http_url().unwrap(), "http://gpu-server:8001");
    }

    #[test]
    fn a_remote_config_missing_what_it_needs_names_the_field() {
        let m: ModelSettings = toml::from_str("backend = \"remote\"").unwrap();
        assert_eq!(m.validate()[0].0, "backend");
        let m: ModelSettings =
            toml::from_str("backend = \"remote\"\n[remote]\nurl = \"http://x:1\"\nmodel_name = \"m\"").unwrap();
        let fields: Vec<String> = m.validate().into_iter().map(|(f, _)| f).collect();
        assert_eq!(fields, ["remote.package_id", "remote.url"]);
        let m: ModelSettings =
            toml::from_str("package = \"p\"\n[remote]\nurl = \"grpc://x:1\"\nmodel_name = \"m\"").unwrap();
        assert_eq!(m.validate()[0].0, "remote");
    }

    #[test]
    fn command_line_specs() {
        let s = RemoteSettings::parse_spec("remote:grpc://127.0.0.1:8001/fp32?package_id=ab&timeout_ms=900").unwrap();
        assert_eq!((s.url.as_str(), s.model_name.as_str()), ("grpc://127.0.0.1:8001", "fp32"));
        assert_eq!((s.package_id.as_deref(), s.timeout_ms), (Some("ab"), 900));
        assert!(RemoteSettings::parse_spec("remote:grpc://127.0.0.1:8001").unwrap_err().contains("model's name"));
        assert!(RemoteSettings::parse_spec("remote:http://h:1/m").unwrap_err().contains("url"));
        assert!(RemoteSettings::parse_spec("remote:grpc://h:1/m?colour=red").unwrap_err().contains("unknown option"));
    }

    #[test]
    fn the_token_comes_from_a_file_or_a_systemd_credential() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tok"), "s3cret\n").unwrap();
        let mut s = RemoteSettings::parse_spec("remote:grpc://h:1/m").unwrap();
        assert!(s.read_token_with(None).unwrap().is_none());
        s.token_file = Some(dir.path().join("tok").display().to_string());
        assert_eq!(s.read_token_with(None).unwrap().unwrap(), "Bearer s3cret");
        s.token_file = Some("credential:tok".into());
        assert_eq!(s.read_token_with(Some(dir.path().into())).unwrap().unwrap(), "Bearer s3cret");
        assert!(s.read_token_with(None).unwrap_err().contains("CREDENTIALS_DIRECTORY"));
        s.token_file = Some("credential:missing".into());
        assert!(s.read_token_with(Some(dir.path().into())).unwrap_err().contains("missing"));
    }

    /// A server that is not there: one line naming it, within the connect timeout.
    #[test]
    fn an_unreachable_server_is_one_line_naming_it() {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let mut m =
            RemoteVcot::new(RemoteSettings::parse_spec(&format!("remote:grpc://127.0.0.1:{port}/m")).unwrap()).unwrap();
        let e = m.query(&RgbImage::new(416, 416), "cup").map(|_| ()).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("model server grpc://127.0.0.1:{port} model m: ")) && e.contains("unreachable"),
            "{e}"
        );
        assert_eq!(e.lines().count(), 1);
    }
}
