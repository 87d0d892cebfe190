//! The library's one error type. Every variant says which operation failed and
//! with what shapes, so a message can be acted on without a debugger.

/// Errors from the compute core.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A kernel was given shapes it cannot run on.
    #[error("{kernel}: {message} (shapes: {shapes})")]
    Shape { kernel: &'static str, message: String, shapes: String },

    /// A buffer or dispatch exceeds what the adapter allows.
    #[error("{kernel}: {what} needs {needed}, but the adapter allows at most {limit}")]
    Limit { kernel: &'static str, what: &'static str, needed: u64, limit: u64 },

    /// No adapter matches the requested device.
    #[error("no adapter matches --device {requested}. Adapters wgpu sees: {available}")]
    NoAdapter { requested: String, available: String },

    /// The adapter refused to create a device (missing features or limits).
    #[error("could not open a device on adapter {adapter}: {source}")]
    RequestDevice { adapter: String, source: wgpu::RequestDeviceError },

    /// A WGSL shader failed to compose, parse or validate.
    #[error("shader {name}: {message}")]
    Shader { name: String, message: String },

    /// wgpu reported a validation or out-of-memory error.
    #[error("GPU error in {context}: {message}")]
    Gpu { context: String, message: String },

    /// Reading a buffer back to the host failed.
    #[error("reading back {what} failed: {message}")]
    Readback { what: String, message: String },

    /// The native CPU executor was asked for something only a wgpu adapter has.
    #[error("{0}")]
    Unsupported(String),

    /// A model's tensors would not fit the memory they are to live in.
    #[error("{0}")]
    TooLarge(String),

    /// A task, its wrappers or the environment thread failed.
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
}

/// Result with the library's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Shorthand for a [`Error::Shape`] with the kernel name and a shape description.
pub(crate) fn shape_error(kernel: &'static str, message: impl Into<String>, shapes: impl Into<String>) -> Error {
    Error::Shape { kernel, message: message.into(), shapes: shapes.into() }
}
