//! The tract runtime: a policy file read, checked against its contract, optimised once, run
//! per frame.

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::{Contract, ACTION_LEN, INPUT_NAME, OUTPUT_NAME};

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
    pub(crate) fn metadata(key: &str, reason: impl Into<String>) -> Self {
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
