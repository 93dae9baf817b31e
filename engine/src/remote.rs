//! The shared cache tier behind the local store: an object store (S3 and S3-compatible
//! stores, Google Cloud Storage, Azure Blob Storage, HTTP/WebDAV) named by `--cache-url`,
//! through the `object_store` crate.
//!
//! It holds the same entry files as the local store's `objects/` folder, under the same
//! names (`objects/ab/abcdef...`), below the URL's path. A local miss is looked up there and,
//! when found, copied into the local store (atomically) and read from it, so every read is
//! checked as a local one is (header, key, length and blake3 of each section): a damaged
//! remote entry is a miss, recomputed, and the new entry replaces it. Every entry the run
//! writes is uploaded. Credentials and options come from the environment, as each store's
//! own tools read them (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`,
//! `AWS_ENDPOINT` for an S3-compatible server, `AWS_ALLOW_HTTP=true` for plain http; the
//! `GOOGLE_*` and `AZURE_*` variables).

use std::sync::Arc;

use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, PutPayload};

/// A remote tier: the store, the path prefix from the URL, and a runtime to drive it from
/// the engine's synchronous code.
pub struct Remote {
    url: String,
    store: Arc<dyn ObjectStore>,
    prefix: ObjectPath,
    runtime: tokio::runtime::Runtime,
}

impl std::fmt::Debug for Remote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Remote({})", self.url)
    }
}

impl Remote {
    /// Connect to the store at `url` (`s3://bucket/prefix`, `gs://...`, `az://...`,
    /// `https://...`), with options from the environment.
    pub fn open(url: &str) -> Result<Remote, String> {
        let parsed = url::Url::parse(url).map_err(|e| format!("--cache-url {url}: not a URL ({e})"))?;
        // Options named as the stores' own tools name them, lower-cased as object_store wants.
        let options = std::env::vars()
            .filter(|(k, _)| ["AWS_", "GOOGLE_", "AZURE_", "OBJECT_STORE_"].iter().any(|p| k.starts_with(p)))
            .map(|(k, v)| (k.to_ascii_lowercase(), v));
        let (store, prefix) = object_store::parse_url_opts(&parsed, options)
            .map_err(|e| format!("--cache-url {url}: cannot use this store: {e}"))?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| format!("--cache-url {url}: cannot start the I/O runtime: {e}"))?;
        Ok(Remote { url: url.to_string(), store: Arc::from(store), prefix, runtime })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    fn path(&self, name: &str) -> ObjectPath {
        name.split('/').fold(self.prefix.clone(), |p, part| p.child(part))
    }

    /// The object `name` (relative to the URL), `None` when there is none.
    pub fn get(&self, name: &str) -> Result<Option<Vec<u8>>, String> {
        let path = self.path(name);
        self.runtime.block_on(async {
            match self.store.get(&path).await {
                Ok(found) => found.bytes().await.map(|b| Some(b.to_vec())).map_err(|e| e.to_string()),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e.to_string()),
            }
        })
    }

    /// Whether the object `name` exists.
    pub fn has(&self, name: &str) -> Result<bool, String> {
        let path = self.path(name);
        self.runtime.block_on(async {
            match self.store.head(&path).await {
                Ok(_) => Ok(true),
                Err(object_store::Error::NotFound { .. }) => Ok(false),
                Err(e) => Err(e.to_string()),
            }
        })
    }

    /// Write the object `name` whole (object stores make a put atomic).
    pub fn put(&self, name: &str, bytes: Vec<u8>) -> Result<(), String> {
        let path = self.path(name);
        self.runtime
            .block_on(async { self.store.put(&path, PutPayload::from(bytes)).await })
            .map(|_| ())
            .map_err(|e| e.to_string())
    }
}
