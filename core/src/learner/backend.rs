//! Which implementation of the learner trains an experiment: the native learner (this crate's
//! kernels, on the CPU) or, in a build with the `tch` feature, libtorch through tch on a CPU
//! or CUDA device. Both compute the same DQN update (docs/method.md §8) and read and write the same
//! learner state and policy files, so a run may warm-start, and a policy be flown, on either.

use serde::{Deserialize, Serialize};

/// A learner backend, as an experiment's config names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// This crate's learner on the kernel in force (`ABS_KERNEL`).
    #[default]
    Native,
    /// libtorch through tch (`--features tch`).
    Tch,
}

impl Backend {
    /// Its name, as configs, records and workers spell it.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Tch => "tch",
        }
    }

    /// Whether this build has it.
    pub fn compiled(self) -> bool {
        match self {
            Backend::Native => true,
            Backend::Tch => cfg!(feature = "tch"),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The environment variable that picks this process's tch device (`cpu` or `cuda:N`); by
/// default the first CUDA device where there is one, else the CPU.
pub const DEVICE_VARIABLE: &str = "ABS_TCH_DEVICE";

/// A device: `cpu`, `cuda` (any CUDA device, as a request) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Device {
    /// The CPU.
    Cpu,
    /// A CUDA device; `None` (only in a request) means any.
    Cuda(Option<usize>),
}

impl Device {
    /// The device a name gives, or why it gives none.
    pub fn parse(text: &str) -> Result<Device, String> {
        let lower = text.trim().to_ascii_lowercase();
        match lower.as_str() {
            "cpu" => return Ok(Device::Cpu),
            "cuda" => return Ok(Device::Cuda(None)),
            _ => {}
        }
        if let Some(index) = lower.strip_prefix("cuda:")
            && !index.is_empty()
            && index.len() <= 3
            && index.bytes().all(|b| b.is_ascii_digit())
            && let Ok(index) = index.parse::<usize>()
        {
            return Ok(Device::Cuda(Some(index)));
        }
        Err(format!("{text:?} is not a device: use cpu, cuda or cuda:N"))
    }

    /// Its name (`cpu`, `cuda`, `cuda:0`).
    pub fn name(self) -> String {
        match self {
            Device::Cpu => "cpu".into(),
            Device::Cuda(None) => "cuda".into(),
            Device::Cuda(Some(index)) => format!("cuda:{index}"),
        }
    }

    /// `cpu` or `cuda`: the kernel a tch result is recorded on (an experiment's iterations all
    /// run on one).
    pub fn kind(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda(_) => "cuda",
        }
    }

    /// Whether this (concrete) device is what `request` asks for.
    pub fn satisfies(self, request: Device) -> bool {
        match request {
            Device::Cuda(None) => matches!(self, Device::Cuda(_)),
            other => self == other,
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl Serialize for Device {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.name())
    }
}

impl<'de> Deserialize<'de> for Device {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Device, D::Error> {
        let text = String::deserialize(deserializer)?;
        Device::parse(&text).map_err(serde::de::Error::custom)
    }
}

/// A learner that can run in this process: the native one, or tch on a concrete device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Learner {
    /// The native learner on the kernel in force.
    Native,
    /// tch on a device this process has.
    Tch(Device),
}

impl Learner {
    /// The learner for an experiment's `backend` and optional `device` request, or why this
    /// process cannot run it. A tch request without a device, or for `cuda`, takes this
    /// process's device ([`DEVICE_VARIABLE`]) where it fits, else the first CUDA device.
    pub fn resolve(backend: Backend, device: Option<Device>) -> Result<Learner, String> {
        match backend {
            Backend::Native => match device {
                None | Some(Device::Cpu) => Ok(Learner::Native),
                Some(other) => Err(format!(
                    "the native backend runs on the CPU, not {other}: ask for backend tch"
                )),
            },
            Backend::Tch => {
                if !Backend::Tch.compiled() {
                    return Err(
                        "this build has no tch backend: build it with --features tch".into()
                    );
                }
                let default = tch_device()?;
                let chosen = match device {
                    None => default,
                    Some(request) if default.satisfies(request) => default,
                    Some(Device::Cuda(None)) => Device::Cuda(Some(0)),
                    Some(request) => request,
                };
                check_present(chosen)?;
                Ok(Learner::Tch(chosen))
            }
        }
    }

    /// Its backend.
    pub fn backend(self) -> Backend {
        match self {
            Learner::Native => Backend::Native,
            Learner::Tch(_) => Backend::Tch,
        }
    }

    /// The kernel its results are recorded on: the native kernel in force, or the device's
    /// kind for tch.
    pub fn kernel(self) -> String {
        match self {
            Learner::Native => super::kernel::current().name().to_owned(),
            Learner::Tch(device) => device.kind().to_owned(),
        }
    }

    /// The device it computes on.
    pub fn device(self) -> Device {
        match self {
            Learner::Native => Device::Cpu,
            Learner::Tch(device) => device,
        }
    }
}

/// This process's tch device: [`DEVICE_VARIABLE`] if set (checked), else `cuda:0` where CUDA
/// is available, else the CPU. An error where the variable names no device or one this
/// machine lacks, or where the build has no tch.
pub fn tch_device() -> Result<Device, String> {
    if !Backend::Tch.compiled() {
        return Err("this build has no tch backend: build it with --features tch".into());
    }
    match std::env::var(DEVICE_VARIABLE) {
        Ok(value) if !value.trim().is_empty() && value.trim() != "auto" => {
            let device = Device::parse(&value).map_err(|e| format!("{DEVICE_VARIABLE}: {e}"))?;
            let device = match device {
                Device::Cuda(None) => Device::Cuda(Some(0)),
                other => other,
            };
            check_present(device).map_err(|e| format!("{DEVICE_VARIABLE}: {e}"))?;
            Ok(device)
        }
        _ => Ok(if cuda_devices() > 0 { Device::Cuda(Some(0)) } else { Device::Cpu }),
    }
}

/// How many CUDA devices libtorch sees (0 without tch).
pub fn cuda_devices() -> usize {
    #[cfg(feature = "tch")]
    {
        usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
    }
    #[cfg(not(feature = "tch"))]
    {
        0
    }
}

/// libtorch's intra-op threads (0 without tch).
pub fn tch_threads() -> usize {
    #[cfg(feature = "tch")]
    {
        usize::try_from(tch::get_num_threads()).unwrap_or(0)
    }
    #[cfg(not(feature = "tch"))]
    {
        0
    }
}

fn check_present(device: Device) -> Result<(), String> {
    match device {
        Device::Cpu => Ok(()),
        Device::Cuda(index) => {
            let index = index.unwrap_or(0);
            let count = cuda_devices();
            if index < count {
                Ok(())
            } else {
                Err(format!(
                    "cuda:{index} is not available here: libtorch sees {count} CUDA device{}",
                    if count == 1 { "" } else { "s" }
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_print_and_match_requests() {
        assert_eq!(Device::parse("cpu"), Ok(Device::Cpu));
        assert_eq!(Device::parse(" CUDA "), Ok(Device::Cuda(None)));
        assert_eq!(Device::parse("cuda:3"), Ok(Device::Cuda(Some(3))));
        for bad in ["", "gpu", "cuda:", "cuda:x", "cuda:-1", "cuda:1000", "cpu:0"] {
            let error = Device::parse(bad).unwrap_err();
            assert!(error.contains("not a device"), "{bad:?}: {error}");
        }
        assert_eq!(Device::Cuda(Some(1)).name(), "cuda:1");
        assert_eq!(Device::Cuda(Some(1)).kind(), "cuda");
        assert!(Device::Cuda(Some(1)).satisfies(Device::Cuda(None)));
        assert!(Device::Cuda(Some(1)).satisfies(Device::Cuda(Some(1))));
        assert!(!Device::Cuda(Some(1)).satisfies(Device::Cuda(Some(0))));
        assert!(!Device::Cpu.satisfies(Device::Cuda(None)));
        let json = serde_json::to_string(&Device::Cuda(Some(2))).unwrap();
        assert_eq!(json, "\"cuda:2\"");
        assert_eq!(serde_json::from_str::<Device>(&json).unwrap(), Device::Cuda(Some(2)));
        assert!(serde_json::from_str::<Device>("\"tpu\"").is_err());
    }

    #[test]
    fn a_learner_resolves_only_where_it_can_run() {
        assert_eq!(Learner::resolve(Backend::Native, None), Ok(Learner::Native));
        assert_eq!(Learner::resolve(Backend::Native, Some(Device::Cpu)), Ok(Learner::Native));
        let error = Learner::resolve(Backend::Native, Some(Device::Cuda(None))).unwrap_err();
        assert!(error.contains("ask for backend tch"), "{error}");
        if !cfg!(feature = "tch") {
            let error = Learner::resolve(Backend::Tch, None).unwrap_err();
            assert!(error.contains("--features tch"), "{error}");
            return;
        }
        assert_eq!(
            Learner::resolve(Backend::Tch, Some(Device::Cpu)),
            Ok(Learner::Tch(Device::Cpu))
        );
        let count = cuda_devices();
        let missing = Learner::resolve(Backend::Tch, Some(Device::Cuda(Some(count))));
        let error = missing.unwrap_err();
        assert!(error.contains(&format!("cuda:{count} is not available")), "{error}");
        if count == 0 {
            // Without a GPU the CUDA path still resolves requests and says why it cannot run.
            assert!(Learner::resolve(Backend::Tch, Some(Device::Cuda(None))).is_err());
            assert_eq!(Learner::resolve(Backend::Tch, None), Ok(Learner::Tch(Device::Cpu)));
        } else {
            let learner = Learner::resolve(Backend::Tch, Some(Device::Cuda(None))).unwrap();
            assert!(matches!(learner, Learner::Tch(Device::Cuda(Some(_)))));
            assert_eq!(learner.kernel(), "cuda");
        }
    }
}
