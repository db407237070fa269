//! The policy runtime: an exported ONNX actor, its contract, and tract to run it.
//!
//! A policy file is an ONNX model with one input `obs` (`[batch, n]` float, `n` the observation
//! layout's length) and one output `action` (`[batch, 3]` float, the actor's tanh output). Its
//! `metadata_props` carry the [`Contract`]: which observation layout it was trained on, how an
//! action becomes a velocity command, the control rate and the camera and marker it assumes, plus
//! the training provenance. The companion refuses a file whose contract it cannot meet.
//!
//! [`Policy::load`] reads and checks the file, fixes the input to `[1, n]` and optimises the model
//! once, as sonos/tract's `examples/onnx-mobilenet-v2` does; [`Policy::act`] only runs it.
//!
//! A policy file is input from outside: what tract would choke on is refused before it sees it
//! (dangling outputs, tensors that are not numbers, whose data does not fill their shape, that
//! live in other files, or that would not fit a companion computer), and what tract still panics
//! on becomes an error ([`guarded`]): a bad file never takes the companion down.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::fmt::Display;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use lvs::layout::ObservationLayout;
use tract_onnx::pb;
use tract_onnx::prelude::*;

/// The input's name in a policy file.
pub const INPUT_NAME: &str = "obs";
/// The output's name in a policy file.
pub const OUTPUT_NAME: &str = "action";
/// Number of action components: velocity (north, east, down).
pub const ACTION_LEN: usize = 3;
/// The only action frame there is: local NED.
pub const ACTION_FRAME: &str = "local_ned";

/// `metadata_props` keys of the contract.
pub mod keys {
    pub const LAYOUT: &str = "landing.layout";
    pub const ACTION_SCALE_M_S: &str = "landing.action_scale_m_s";
    pub const ACTION_FRAME: &str = "landing.action_frame";
    pub const CONTROL_RATE_HZ: &str = "landing.control_rate_hz";
    pub const CAMERA_WIDTH_PX: &str = "landing.camera_width_px";
    pub const CAMERA_HEIGHT_PX: &str = "landing.camera_height_px";
    pub const CAMERA_FOV_DEG: &str = "landing.camera_fov_deg";
    pub const MARKER_SIDE_M: &str = "landing.marker_side_m";
    /// Prefix of every provenance entry (`provenance.algo`, `provenance.seed`, ...).
    pub const PROVENANCE_PREFIX: &str = "provenance.";
}

/// What a policy file promises and assumes.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// The observation the network reads, in order (`landing.layout`).
    pub layout: ObservationLayout,
    /// Velocity per unit action, m/s, for (north, east, down) (`landing.action_scale_m_s`, e.g.
    /// "2,2,1"): the PX4 velocity limits the actor was trained under.
    pub action_scale_m_s: [f32; 3],
    /// Actions per second the policy was trained at (`landing.control_rate_hz`).
    pub control_rate_hz: f64,
    /// Camera image width the LVS state was computed from, pixels (`landing.camera_width_px`).
    pub camera_width_px: u32,
    /// Camera image height, pixels (`landing.camera_height_px`).
    pub camera_height_px: u32,
    /// Camera horizontal field of view, degrees (`landing.camera_fov_deg`).
    pub camera_fov_deg: f64,
    /// Side of the printed marker, metres (`landing.marker_side_m`).
    pub marker_side_m: f64,
    /// How the policy was made: algo, seed, episodes, preset, command, git commit...
    /// (`provenance.<key>`).
    pub provenance: BTreeMap<String, String>,
}

impl Contract {
    /// The contract as ONNX `metadata_props` entries (key, value), in a fixed order.
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let s = self.action_scale_m_s;
        let mut out = vec![
            (keys::LAYOUT, self.layout.name().to_string()),
            (
                keys::ACTION_SCALE_M_S,
                format!("{},{},{}", s[0], s[1], s[2]),
            ),
            (keys::ACTION_FRAME, ACTION_FRAME.to_string()),
            (keys::CONTROL_RATE_HZ, self.control_rate_hz.to_string()),
            (keys::CAMERA_WIDTH_PX, self.camera_width_px.to_string()),
            (keys::CAMERA_HEIGHT_PX, self.camera_height_px.to_string()),
            (keys::CAMERA_FOV_DEG, self.camera_fov_deg.to_string()),
            (keys::MARKER_SIDE_M, self.marker_side_m.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect::<Vec<_>>();
        out.extend(
            self.provenance
                .iter()
                .map(|(k, v)| (format!("{}{k}", keys::PROVENANCE_PREFIX), v.clone())),
        );
        out
    }

    /// Reads a contract from `metadata_props` entries. Unknown keys are ignored; a missing or
    /// unparseable contract key is a [`PolicyError::Metadata`] naming it.
    pub fn from_metadata(entries: &[(String, String)]) -> Result<Contract, PolicyError> {
        let get = |key: &str| -> Result<&str, PolicyError> {
            entries
                .iter()
                .find(|(k, _)| k == key)
                .map(|(_, v)| v.trim())
                .ok_or_else(|| PolicyError::metadata(key, "missing"))
        };
        let layout_name = get(keys::LAYOUT)?;
        let layout = ObservationLayout::from_name(layout_name).ok_or_else(|| {
            let known: Vec<_> = ObservationLayout::ALL.iter().map(|l| l.name()).collect();
            PolicyError::metadata(
                keys::LAYOUT,
                format!(
                    "unknown layout {layout_name:?} (known: {})",
                    known.join(", ")
                ),
            )
        })?;
        let frame = get(keys::ACTION_FRAME)?;
        if frame != ACTION_FRAME {
            return Err(PolicyError::metadata(
                keys::ACTION_FRAME,
                format!("unsupported frame {frame:?} (only {ACTION_FRAME:?})"),
            ));
        }
        let scale_text = get(keys::ACTION_SCALE_M_S)?;
        let scale: Vec<f32> = scale_text
            .split(',')
            .map(|v| v.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| {
                PolicyError::metadata(keys::ACTION_SCALE_M_S, format!("{scale_text:?}: {e}"))
            })?;
        let action_scale_m_s: [f32; 3] = scale.as_slice().try_into().map_err(|_| {
            PolicyError::metadata(
                keys::ACTION_SCALE_M_S,
                format!("{scale_text:?}: expected 3 comma-separated values"),
            )
        })?;
        if !action_scale_m_s.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(PolicyError::metadata(
                keys::ACTION_SCALE_M_S,
                format!("{scale_text:?}: every scale must be finite and > 0"),
            ));
        }
        let positive = |key: &str| -> Result<f64, PolicyError> {
            let v: f64 = parse(key, get(key)?)?;
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(PolicyError::metadata(
                    key,
                    format!("{v} must be finite and > 0"),
                ))
            }
        };
        let pixels = |key: &str| -> Result<u32, PolicyError> {
            match parse::<u32>(key, get(key)?)? {
                0 => Err(PolicyError::metadata(key, "must be > 0")),
                v => Ok(v),
            }
        };
        let camera_fov_deg = positive(keys::CAMERA_FOV_DEG)?;
        if camera_fov_deg >= 180.0 {
            return Err(PolicyError::metadata(
                keys::CAMERA_FOV_DEG,
                format!("{camera_fov_deg} must be < 180"),
            ));
        }
        let provenance = entries
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix(keys::PROVENANCE_PREFIX)
                    .map(|k| (k.to_string(), v.clone()))
            })
            .collect();
        Ok(Contract {
            layout,
            action_scale_m_s,
            control_rate_hz: positive(keys::CONTROL_RATE_HZ)?,
            camera_width_px: pixels(keys::CAMERA_WIDTH_PX)?,
            camera_height_px: pixels(keys::CAMERA_HEIGHT_PX)?,
            camera_fov_deg,
            marker_side_m: positive(keys::MARKER_SIDE_M)?,
            provenance,
        })
    }

    /// The velocity command for an action: each component clamped to [-1, 1] (the tanh range)
    /// and multiplied by `action_scale_m_s`. The action's components are (north, east, down) in
    /// local NED, so the result is a local-NED velocity in m/s (down positive), ready for
    /// SET_POSITION_TARGET_LOCAL_NED. A NaN component stays NaN: check [`Policy::act`]'s result.
    pub fn velocity_ned_m_s(&self, action: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| action[i].clamp(-1.0, 1.0) * self.action_scale_m_s[i])
    }
}

fn parse<T: FromStr>(key: &str, text: &str) -> Result<T, PolicyError>
where
    T::Err: Display,
{
    text.parse()
        .map_err(|e| PolicyError::metadata(key, format!("{text:?}: {e}")))
}

/// Why a policy cannot be loaded or run. Each message is one line and names the file.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot read policy {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("not an ONNX model: {}: {reason}", .path.display())]
    NotOnnx { path: PathBuf, reason: String },
    /// A contract key is missing or wrong. `path` is empty when the metadata came from no file.
    #[error("{}metadata {key}: {reason}", at(.path))]
    Metadata {
        path: PathBuf,
        key: String,
        reason: String,
    },
    #[error("{}: {what}: expected {expected}, found {found}", .path.display())]
    Shape {
        path: PathBuf,
        what: String,
        expected: String,
        found: String,
    },
    #[error("{}: tensor `{name}`: {reason}", .path.display())]
    Tensor {
        path: PathBuf,
        name: String,
        reason: String,
    },
    #[error("{}: tract cannot load the model: {reason}", .path.display())]
    Load { path: PathBuf, reason: String },
    #[error("{}: observation has {found} values, the layout {layout} needs {expected}", .path.display())]
    ObsLength {
        path: PathBuf,
        layout: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("{}: observation value {index} ({field}) is not finite", .path.display())]
    NonFiniteObs {
        path: PathBuf,
        index: usize,
        field: &'static str,
    },
    #[error("{}: running the model failed: {reason}", .path.display())]
    Run { path: PathBuf, reason: String },
    #[error("{}: non-finite action {action:?}", .path.display())]
    NonFinite { path: PathBuf, action: [f32; 3] },
}

fn at(path: &Path) -> String {
    if path.as_os_str().is_empty() {
        String::new()
    } else {
        format!("{}: ", path.display())
    }
}

impl PolicyError {
    fn metadata(key: &str, reason: impl Into<String>) -> Self {
        Self::Metadata {
            path: PathBuf::new(),
            key: key.to_string(),
            reason: reason.into(),
        }
    }

    fn with_path(self, file: &Path) -> Self {
        match self {
            Self::Metadata { key, reason, .. } => Self::Metadata {
                path: file.to_path_buf(),
                key,
                reason,
            },
            other => other,
        }
    }
}

/// A loaded, checked and optimised policy.
#[derive(Debug)]
pub struct Policy {
    path: PathBuf,
    contract: Contract,
    plan: Arc<TypedRunnableModel>,
}

impl Policy {
    /// Reads the ONNX file at `path`, its contract from `metadata_props`, checks the graph's
    /// input `obs` ([batch, n] float, n = the layout's length) and output `action` ([batch, 3]),
    /// fixes the input to [1, n] and optimises the model once.
    pub fn load(path: &Path) -> Result<Policy, PolicyError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// [`Policy::load`] of a file's bytes; `path` names it in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Policy, PolicyError> {
        let not_onnx = |reason: String| PolicyError::NotOnnx {
            path: path.to_path_buf(),
            reason,
        };
        let onnx = tract_onnx::onnx();
        let proto = onnx
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| not_onnx(format!("{e:#}")))?;
        let graph = match (
            &proto.graph,
            proto.ir_version,
            proto.opset_import.is_empty(),
        ) {
            (Some(graph), 1.., false) => graph,
            _ => return Err(not_onnx("no graph, IR version or opset".into())),
        };
        let metadata: Vec<(String, String)> = proto
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        let contract = Contract::from_metadata(&metadata).map_err(|e| e.with_path(path))?;
        let n = contract.layout.n_values();
        check_graph(path, graph, n)?;
        check_tensors(path, graph)?;

        let load = |reason: String| PolicyError::Load {
            path: path.to_path_buf(),
            reason: reason.replace('\n', " "),
        };
        let typed = guarded(|| {
            onnx.model_for_proto_model(&proto)
                .and_then(|m| m.with_input_fact(0, f32::fact([1, n]).into()))
                .and_then(|m| m.into_optimized())
        })
        .map_err(load)?
        .map_err(|e| load(format!("{e:#}")))?;
        let found = typed
            .output_fact(0)
            .map_err(|e| load(format!("{e:#}")))?
            .clone();
        let shape_ok = found.datum_type == f32::datum_type()
            && found.shape.as_concrete() == Some(&[1, ACTION_LEN][..]);
        if !shape_ok {
            return Err(PolicyError::Shape {
                path: path.to_path_buf(),
                what: format!("output `{OUTPUT_NAME}` for one observation"),
                expected: format!("[1, {ACTION_LEN}] f32"),
                found: format!("{found:?}"),
            });
        }
        let plan = guarded(|| typed.into_runnable())
            .map_err(load)?
            .map_err(|e| load(format!("{e:#}")))?;
        Ok(Policy {
            path: path.to_path_buf(),
            contract,
            plan,
        })
    }

    /// The file's contract.
    pub fn contract(&self) -> &Contract {
        &self.contract
    }

    /// The file it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The network's raw action (tanh output, (north, east, down) in local NED, each in [-1, 1]
    /// for a well-formed actor) for one observation laid out as the contract's layout. Turn it
    /// into a command with [`Contract::velocity_ned_m_s`]. A non-finite observation value is
    /// refused (a ReLU could otherwise hide it behind a plausible action).
    pub fn act(&self, obs: &[f32]) -> Result<[f32; 3], PolicyError> {
        let layout = self.contract.layout;
        let expected = layout.n_values();
        if obs.len() != expected {
            return Err(PolicyError::ObsLength {
                path: self.path.clone(),
                layout: layout.name(),
                expected,
                found: obs.len(),
            });
        }
        if let Some(index) = obs.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::NonFiniteObs {
                path: self.path.clone(),
                index,
                field: layout.fields()[index],
            });
        }
        let run = |e: TractError| PolicyError::Run {
            path: self.path.clone(),
            reason: format!("{e:#}").replace('\n', " "),
        };
        let input = Tensor::from_shape(&[1, expected], obs).map_err(run)?;
        let outputs = guarded(|| self.plan.run(tvec!(input.into_tvalue())))
            .map_err(|reason| PolicyError::Run {
                path: self.path.clone(),
                reason,
            })?
            .map_err(run)?;
        let view = outputs[0].to_plain_array_view::<f32>().map_err(run)?;
        let values: Vec<f32> = view.iter().copied().collect();
        let action: [f32; 3] = values.as_slice().try_into().map_err(|_| PolicyError::Run {
            path: self.path.clone(),
            reason: format!("output has {} values, expected {ACTION_LEN}", values.len()),
        })?;
        if action.iter().all(|v| v.is_finite()) {
            Ok(action)
        } else {
            Err(PolicyError::NonFinite {
                path: self.path.clone(),
                action,
            })
        }
    }
}

/// Most values a policy's tensors may hold together: 16 M (64 MB as f32; the shipped actor has
/// 5,571). A file that declares more would exhaust a companion computer's memory in tract.
pub const MAX_POLICY_VALUES: u64 = 1 << 24;

/// Bytes per value of the ONNX tensor data types tract loads (`TensorProto.DataType`), `None`
/// for the others (strings, complex numbers, bfloat16, the 8- and 4-bit floats).
fn value_bytes(data_type: i32) -> Option<u64> {
    use pb::tensor_proto::DataType as T;
    match T::try_from(data_type).ok()? {
        T::Uint8 | T::Int8 | T::Bool => Some(1),
        T::Uint16 | T::Int16 | T::Float16 => Some(2),
        T::Float | T::Int32 | T::Uint32 => Some(4),
        T::Int64 | T::Uint64 | T::Double => Some(8),
        _ => None,
    }
}

/// Checks every tensor of the graph (initializers and the constant tensors of node attributes)
/// before tract reads them: a data type tract loads, data in the file (not external), exactly
/// as many values as the shape says, and at most [`MAX_POLICY_VALUES`] in all. A policy has no
/// subgraphs (If, Loop, Scan): their tensors would escape these checks.
fn check_tensors(path: &Path, graph: &pb::GraphProto) -> Result<(), PolicyError> {
    use pb::tensor_proto::DataType as T;
    let error = |name: &str, reason: String| PolicyError::Tensor {
        path: path.to_path_buf(),
        name: name.to_string(),
        reason,
    };
    let mut tensors: Vec<&pb::TensorProto> = graph.initializer.iter().collect();
    for node in &graph.node {
        for a in &node.attribute {
            if a.g.is_some() || !a.graphs.is_empty() {
                return Err(error(
                    &node.name,
                    format!(
                        "{} node has a subgraph: not allowed in a policy",
                        node.op_type
                    ),
                ));
            }
            tensors.extend(a.t.iter().chain(&a.tensors));
        }
    }
    let mut total: u64 = 0;
    for t in tensors {
        let name = t.name.as_str();
        let bytes = value_bytes(t.data_type).ok_or_else(|| {
            error(
                name,
                format!("data type {} is not a number type tract loads", t.data_type),
            )
        })?;
        if !t.external_data.is_empty() || t.data_location.unwrap_or(0) != 0 {
            return Err(error(
                name,
                "its data is in another file: not allowed in a policy".into(),
            ));
        }
        let values = t.dims.iter().try_fold(1u64, |n, &d| {
            u64::try_from(d).ok().and_then(|d| n.checked_mul(d))
        });
        let values = match values {
            Some(v) if total.saturating_add(v) <= MAX_POLICY_VALUES => v,
            _ => {
                return Err(error(
                    name,
                    format!(
                        "shape {:?}: more than the {MAX_POLICY_VALUES} values a policy may hold",
                        t.dims
                    ),
                ))
            }
        };
        total += values;
        let stored = if !t.raw_data.is_empty() {
            t.raw_data.len() as u64 / bytes
        } else {
            let n = match T::try_from(t.data_type) {
                Ok(T::Float) => t.float_data.len(),
                Ok(T::Int64) => t.int64_data.len(),
                Ok(T::Double) => t.double_data.len(),
                Ok(T::Uint32 | T::Uint64) => t.uint64_data.len(),
                _ => t.int32_data.len(),
            };
            n as u64
        };
        if stored != values || (!t.raw_data.is_empty() && t.raw_data.len() as u64 % bytes != 0) {
            return Err(error(
                name,
                format!(
                    "shape {:?} holds {values} values, its data {stored}",
                    t.dims
                ),
            ));
        }
    }
    Ok(())
}

thread_local! {
    /// Whether this thread runs tract inside [`guarded`].
    static GUARDED: Cell<bool> = const { Cell::new(false) };
    /// The message of the panic [`guarded`] caught.
    static CAUGHT: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Runs `f` (tract on a policy) so that a panic in it becomes `Err(message)`, printed nowhere:
/// tract panics on some malformed models (`unimplemented!` corners) that pass every check here.
/// The first call wraps the process's panic hook: inside `guarded` on this thread it keeps the
/// message; elsewhere it calls the hook that was there before.
fn guarded<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if GUARDED.get() {
                let at = info
                    .location()
                    .map(|l| format!(" at {l}"))
                    .unwrap_or_default();
                let message = info.payload_as_str().unwrap_or("a panic");
                CAUGHT.set(Some(format!("tract panicked: {message}{at}")));
            } else {
                previous(info)
            }
        }));
    });
    GUARDED.set(true);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARDED.set(false);
    result.map_err(|_| CAUGHT.take().unwrap_or_else(|| "tract panicked".into()))
}

/// Checks the graph's declared input and output against the contract, before tract sees them
/// (tract indexes its outputs by name and would panic on a dangling one).
fn check_graph(path: &Path, graph: &pb::GraphProto, n_obs: usize) -> Result<(), PolicyError> {
    let shape_err = |what: &str, expected: String, found: String| PolicyError::Shape {
        path: path.to_path_buf(),
        what: what.to_string(),
        expected,
        found,
    };
    let initialized: Vec<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !initialized.contains(&i.name.as_str()))
        .collect();
    let names = |v: &[&pb::ValueInfoProto]| {
        let n: Vec<_> = v.iter().map(|i| i.name.as_str()).collect();
        format!("{n:?}")
    };
    let input = match inputs.as_slice() {
        [one] if one.name == INPUT_NAME => *one,
        _ => {
            return Err(shape_err(
                "graph inputs",
                format!("one input `{INPUT_NAME}`"),
                names(&inputs),
            ))
        }
    };
    let outputs: Vec<&pb::ValueInfoProto> = graph.output.iter().collect();
    let output = match outputs.as_slice() {
        [one] if one.name == OUTPUT_NAME => *one,
        _ => {
            return Err(shape_err(
                "graph outputs",
                format!("one output `{OUTPUT_NAME}`"),
                names(&outputs),
            ))
        }
    };
    let produced = graph.node.iter().flat_map(|n| n.output.iter());
    let known = produced
        .map(String::as_str)
        .chain(initialized.iter().copied())
        .chain(std::iter::once(INPUT_NAME))
        .any(|name| name == OUTPUT_NAME);
    if !known {
        return Err(shape_err(
            "graph output `action`",
            "produced by a node".into(),
            "nothing produces it".into(),
        ));
    }
    let expected_in = format!("[batch, {n_obs}] float");
    match declared(input) {
        Some((1, dims)) if dims.len() == 2 && dims[1] == Some(n_obs as i64) => {}
        found => return Err(shape_err("input `obs`", expected_in, describe(found))),
    }
    match declared(output) {
        Some((_, dims)) if dims.len() == 2 && matches!(dims[1], None | Some(3)) => Ok(()),
        None => Ok(()), // no declared type: tract's inferred shape is checked after loading
        found => Err(shape_err(
            "output `action`",
            format!("[batch, {ACTION_LEN}]"),
            describe(found),
        )),
    }
}

/// (element type, dims with `None` for a symbolic one) of a declared tensor value.
type Declared = (i32, Vec<Option<i64>>);

fn declared(v: &pb::ValueInfoProto) -> Option<Declared> {
    use pb::tensor_shape_proto::dimension::Value;
    let pb::type_proto::Value::TensorType(t) = v.r#type.as_ref()?.value.as_ref()?;
    let dims = t
        .shape
        .as_ref()?
        .dim
        .iter()
        .map(|d| match d.value {
            Some(Value::DimValue(v)) => Some(v),
            _ => None,
        })
        .collect();
    Some((t.elem_type, dims))
}

fn describe(found: Option<Declared>) -> String {
    match found {
        None => "no declared tensor shape".into(),
        Some((elem, dims)) => {
            let dims: Vec<String> = dims
                .iter()
                .map(|d| d.map_or("?".into(), |v| v.to_string()))
                .collect();
            let elem = pb::tensor_proto::DataType::try_from(elem)
                .map_or(format!("type {elem}"), |t| format!("{t:?}").to_lowercase());
            format!("[{}] {elem}", dims.join(", "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract() -> Contract {
        Contract {
            layout: ObservationLayout::Lvs9AltVel,
            action_scale_m_s: [2.0, 2.0, 1.0],
            control_rate_hz: 30.0,
            camera_width_px: 320,
            camera_height_px: 240,
            camera_fov_deg: 120.0,
            marker_side_m: 0.6,
            provenance: BTreeMap::from([
                ("algo".to_string(), "td3".to_string()),
                ("seed".to_string(), "7".to_string()),
            ]),
        }
    }

    #[test]
    fn contract_round_trips_through_metadata() {
        let c = contract();
        let meta = c.to_metadata();
        assert!(meta.contains(&("landing.action_scale_m_s".into(), "2,2,1".into())));
        assert!(meta.contains(&("landing.layout".into(), "lvs9_alt_vel".into())));
        assert!(meta.contains(&("landing.action_frame".into(), "local_ned".into())));
        assert!(meta.contains(&("provenance.algo".into(), "td3".into())));
        assert_eq!(Contract::from_metadata(&meta).unwrap(), c);
        let odd = Contract {
            action_scale_m_s: [0.1, 1.0 / 3.0, 2.5e-3],
            control_rate_hz: 1.0 / 7.0,
            camera_fov_deg: 87.123456789,
            marker_side_m: 0.3,
            ..c
        };
        assert_eq!(Contract::from_metadata(&odd.to_metadata()).unwrap(), odd);
    }

    #[test]
    fn every_missing_or_bad_key_is_named() {
        let meta = contract().to_metadata();
        for key in meta.iter().map(|(k, _)| k.clone()) {
            if key.starts_with(keys::PROVENANCE_PREFIX) {
                continue;
            }
            let without: Vec<_> = meta.iter().filter(|(k, _)| *k != key).cloned().collect();
            match Contract::from_metadata(&without) {
                Err(PolicyError::Metadata { key: k, reason, .. }) => {
                    assert_eq!(k, key);
                    assert_eq!(reason, "missing");
                }
                other => panic!("{key}: {other:?}"),
            }
        }
        let bad = [
            (keys::LAYOUT, "lvs10"),
            (keys::ACTION_SCALE_M_S, "2,2"),
            (keys::ACTION_SCALE_M_S, "2,x,1"),
            (keys::ACTION_SCALE_M_S, "2,-2,1"),
            (keys::ACTION_FRAME, "body_frd"),
            (keys::CONTROL_RATE_HZ, "fast"),
            (keys::CONTROL_RATE_HZ, "0"),
            (keys::CAMERA_WIDTH_PX, "-320"),
            (keys::CAMERA_HEIGHT_PX, "0"),
            (keys::CAMERA_FOV_DEG, "180"),
            (keys::MARKER_SIDE_M, "NaN"),
        ];
        for (key, value) in bad {
            let changed: Vec<_> = meta
                .iter()
                .map(|(k, v)| {
                    let v = if k == key {
                        value.to_string()
                    } else {
                        v.clone()
                    };
                    (k.clone(), v)
                })
                .collect();
            match Contract::from_metadata(&changed) {
                Err(e @ PolicyError::Metadata { .. }) => {
                    let msg = e.to_string();
                    assert!(msg.starts_with(&format!("metadata {key}: ")), "{msg}");
                }
                other => panic!("{key}={value}: {other:?}"),
            }
        }
    }

    #[test]
    fn velocity_is_the_clamped_action_times_the_scale() {
        let c = contract();
        assert_eq!(c.velocity_ned_m_s([0.5, -0.25, 1.0]), [1.0, -0.5, 1.0]);
        assert_eq!(c.velocity_ned_m_s([3.0, -7.0, -1.5]), [2.0, -2.0, -1.0]);
    }

    #[test]
    fn files_that_are_not_onnx_are_refused() {
        let dir = std::env::temp_dir().join(format!("policy-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = dir.join("notes.onnx");
        std::fs::write(&text, "this is a text file, not a model\n").unwrap();
        let empty = dir.join("empty.onnx");
        std::fs::write(&empty, b"").unwrap();
        for path in [&text, &empty] {
            let e = Policy::load(path).unwrap_err();
            assert!(matches!(e, PolicyError::NotOnnx { .. }), "{e:?}");
            assert!(e.to_string().starts_with("not an ONNX model: "), "{e}");
        }
        let missing = dir.join("missing.onnx");
        assert!(matches!(
            Policy::load(&missing),
            Err(PolicyError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
