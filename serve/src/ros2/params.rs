//! The node's parameters: defaults, then a parameters file (`--params FILE`, YAML or JSON), then
//! command-line flags, each overriding the one before.
//!
//! The file is either flat (`model_dir: /models/openvla`) or in the ROS 2 layout
//! (`vla_policy: {ros__parameters: {...}}`, any node name or `/**`). YAML files may use the subset a
//! ROS parameters file needs: nested block mappings, scalars (plain, `"double"` or `'single'`
//! quoted), `#` comments. JSON files are read by `serde_json`.
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use serde_json::{Map, Value};

/// Errors in parameters.
#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    #[error("{path}: {msg}")]
    File { path: PathBuf, msg: String },
    #[error("parameter {name}: {msg}")]
    Invalid { name: &'static str, msg: String },
}

/// Everything the node needs, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeParams {
    pub model_dir: PathBuf,
    /// `cpu`, `cuda` or `cuda:N`.
    pub device: String,
    pub unnorm_key: Option<String>,
    /// Apply OpenVLA's LIBERO evaluation transforms (180° image rotation, JPEG round trip with feature
    /// `jpeg`, center crop; binarized gripper).
    pub libero: bool,
    pub image_topic: String,
    pub instruction_topic: String,
    pub twist_topic: String,
    pub gripper_topic: String,
    pub action_topic: String,
    pub node_name: String,
    pub namespace: String,
    pub control_period: Duration,
    pub frame_id: String,
    pub velocity_scale: f64,
    pub watchdog_timeout: Duration,
    /// A zero twist follows an action not replaced within this time (`None`: off).
    pub action_timeout: Option<Duration>,
    pub domain_id: u16,
    /// Instruction of the warm-up [`load_policy`](super::load_policy) runs before the node
    /// subscribes (`None`: no warm-up).
    pub warm_up_instruction: Option<String>,
}

/// Parameters as they appear in a file or on the command line: every one optional.
#[derive(Debug, Clone, Default, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct ParamOverrides {
    /// Model directory (Hugging Face OpenVLA layout).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// cpu, cuda or cuda:N [default: cpu].
    #[arg(long)]
    pub device: Option<String>,
    /// Dataset statistics that un-normalize actions (required when the model has several).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// LIBERO evaluation transforms (rotated, center-cropped image; binarized gripper) [default: false].
    #[arg(long)]
    pub libero: Option<bool>,
    /// sensor_msgs/Image input [default: /camera/image_raw].
    #[arg(long)]
    pub image_topic: Option<String>,
    /// std_msgs/String input [default: /vla/instruction].
    #[arg(long)]
    pub instruction_topic: Option<String>,
    /// geometry_msgs/TwistStamped output [default: /servo_node/delta_twist_cmds].
    #[arg(long)]
    pub twist_topic: Option<String>,
    /// std_msgs/Float64 gripper output [default: /vla/gripper_command].
    #[arg(long)]
    pub gripper_topic: Option<String>,
    /// std_msgs/Float32MultiArray raw 7-D action output [default: /vla/action].
    #[arg(long)]
    pub action_topic: Option<String>,
    /// Node name [default: vla_policy].
    #[arg(long)]
    pub node_name: Option<String>,
    /// Node namespace [default: /].
    #[arg(long)]
    pub namespace: Option<String>,
    /// Control period in seconds: at most one inference starts per period, and twists are the
    /// action's deltas divided by it [default: 0.2].
    #[arg(long)]
    pub control_period: Option<f64>,
    /// frame_id of the published twists [default: base_link].
    #[arg(long)]
    pub frame_id: Option<String>,
    /// Factor on the twist (deltas × scale / period) [default: 1.0].
    #[arg(long)]
    pub velocity_scale: Option<f64>,
    /// Seconds without a fresh frame before the twist output is held at zero; also the oldest frame
    /// that may be acted on [default: 1.0].
    #[arg(long)]
    pub watchdog_timeout: Option<f64>,
    /// Seconds after which an action not followed by another is followed by a zero twist (0: off)
    /// [default: 0].
    #[arg(long)]
    pub action_timeout: Option<f64>,
    /// ROS domain id [default: $ROS_DOMAIN_ID, else 0].
    #[arg(long)]
    pub domain_id: Option<u16>,
    /// Before subscribing, run two actions on a gray frame with this instruction (kernels
    /// compiled, GEMM tiles tuned, on CUDA the action graph recorded for its prompt length), so
    /// the first frame is acted on at full speed [default: none].
    #[arg(long)]
    pub warm_up_instruction: Option<String>,
}

impl ParamOverrides {
    /// Reads a parameters file (JSON when it ends in `.json` or starts with `{`, else YAML).
    pub fn from_file(path: &Path) -> Result<Self, ParamError> {
        let err = |msg: String| ParamError::File { path: path.to_path_buf(), msg };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let value = if path.extension().is_some_and(|e| e == "json") || text.trim_start().starts_with('{') {
            serde_json::from_str(&text).map_err(|e| err(format!("invalid JSON: {e}")))?
        } else {
            parse_yaml_subset(&text).map_err(err)?
        };
        Self::from_value(value).map_err(err)
    }

    /// From a parsed file: flat, or `{<node>: {ros__parameters: {...}}}`.
    pub fn from_value(value: Value) -> Result<Self, String> {
        let Value::Object(top) = value else { return Err("the parameters must be a mapping".into()) };
        let params = if top.len() == 1 && top.values().next().is_some_and(|v| v.get("ros__parameters").is_some()) {
            let (_, node) = top.into_iter().next().unwrap();
            node.get("ros__parameters").cloned().unwrap_or_default()
        } else {
            Value::Object(top)
        };
        serde_json::from_value(params).map_err(|e| e.to_string())
    }

    /// `self`, with every parameter that `over` sets replaced.
    pub fn merged(self, over: ParamOverrides) -> ParamOverrides {
        macro_rules! pick {
            ($($f:ident),*) => { ParamOverrides { $($f: over.$f.or(self.$f)),* } };
        }
        pick!(
            model_dir,
            device,
            unnorm_key,
            libero,
            image_topic,
            instruction_topic,
            twist_topic,
            gripper_topic,
            action_topic,
            node_name,
            namespace,
            control_period,
            frame_id,
            velocity_scale,
            watchdog_timeout,
            action_timeout,
            domain_id,
            warm_up_instruction
        )
    }

    /// Applies the defaults and checks every value. `env_domain`: `$ROS_DOMAIN_ID`, if set.
    pub fn resolve(self, env_domain: Option<&str>) -> Result<NodeParams, ParamError> {
        let secs = |name: &'static str, v: f64, allow_zero: bool| -> Result<Duration, ParamError> {
            if !v.is_finite() || v < 0.0 || (!allow_zero && v == 0.0) || v > 1e6 {
                return Err(ParamError::Invalid { name, msg: format!("{v} is not a positive number of seconds") });
            }
            Ok(Duration::from_secs_f64(v))
        };
        let model_dir = self.model_dir.ok_or(ParamError::Invalid {
            name: "model_dir",
            msg: "is required (--model-dir or model_dir in --params)".into(),
        })?;
        let device = self.device.unwrap_or_else(|| "cpu".into());
        device
            .parse::<vla_runtime::Device>()
            .map_err(|e| ParamError::Invalid { name: "device", msg: e.to_string() })?;
        let control_period = secs("control_period", self.control_period.unwrap_or(0.2), false)?;
        let watchdog_timeout = secs("watchdog_timeout", self.watchdog_timeout.unwrap_or(1.0), false)?;
        let action_timeout = match self.action_timeout {
            None => None,
            Some(v) => Some(secs("action_timeout", v, true)?).filter(|d| !d.is_zero()),
        };
        let velocity_scale = self.velocity_scale.unwrap_or(1.0);
        if !velocity_scale.is_finite() {
            return Err(ParamError::Invalid { name: "velocity_scale", msg: format!("{velocity_scale} is not finite") });
        }
        let domain_id = match (self.domain_id, env_domain.map(str::trim).filter(|s| !s.is_empty())) {
            (Some(d), _) => d,
            (None, Some(s)) => s.parse().map_err(|_| ParamError::Invalid {
                name: "domain_id",
                msg: format!("ROS_DOMAIN_ID={s:?} is not a domain id"),
            })?,
            (None, None) => 0,
        };
        // RTPS port mapping: 7400 + 250 * domain must stay below 65536 (DDS allows 0..=232).
        if domain_id > 232 {
            return Err(ParamError::Invalid { name: "domain_id", msg: format!("{domain_id} is above 232") });
        }
        let p = NodeParams {
            model_dir,
            device,
            unnorm_key: self.unnorm_key.filter(|k| !k.is_empty()),
            libero: self.libero.unwrap_or(false),
            image_topic: self.image_topic.unwrap_or_else(|| "/camera/image_raw".into()),
            instruction_topic: self.instruction_topic.unwrap_or_else(|| "/vla/instruction".into()),
            twist_topic: self.twist_topic.unwrap_or_else(|| "/servo_node/delta_twist_cmds".into()),
            gripper_topic: self.gripper_topic.unwrap_or_else(|| "/vla/gripper_command".into()),
            action_topic: self.action_topic.unwrap_or_else(|| "/vla/action".into()),
            node_name: self.node_name.unwrap_or_else(|| "vla_policy".into()),
            namespace: self.namespace.unwrap_or_else(|| "/".into()),
            control_period,
            frame_id: self.frame_id.unwrap_or_else(|| "base_link".into()),
            velocity_scale,
            watchdog_timeout,
            action_timeout,
            domain_id,
            warm_up_instruction: self.warm_up_instruction.filter(|s| !s.trim().is_empty()),
        };
        for (name, topic) in [
            ("image_topic", &p.image_topic),
            ("instruction_topic", &p.instruction_topic),
            ("twist_topic", &p.twist_topic),
            ("gripper_topic", &p.gripper_topic),
            ("action_topic", &p.action_topic),
        ] {
            ros2_client::Name::parse(topic)
                .map_err(|e| ParamError::Invalid { name, msg: format!("{topic:?} is not a ROS name: {e:?}") })?;
        }
        ros2_client::NodeName::new(&p.namespace, &p.node_name)
            .map_err(|e| ParamError::Invalid { name: "node_name", msg: format!("{e:?}") })?;
        Ok(p)
    }
}

/// Parses the YAML subset of ROS parameter files into a JSON value (see the module docs).
pub fn parse_yaml_subset(text: &str) -> Result<Value, String> {
    // (indent, map) stack; the bottom is the document.
    let mut stack: Vec<(usize, Map<String, Value>, Option<String>)> = vec![(0, Map::new(), None)];
    let mut pending_child: Option<(usize, String)> = None; // key waiting for a nested mapping
    for (no, raw) in text.lines().enumerate() {
        let line_no = no + 1;
        let line = strip_comment(raw);
        if line.trim().is_empty() || line.trim() == "---" {
            continue;
        }
        if line.contains('\t') {
            return Err(format!("line {line_no}: tabs are not allowed in YAML indentation"));
        }
        let indent = line.len() - line.trim_start().len();
        let body = line.trim();
        if body.starts_with("- ") || body == "-" {
            return Err(format!("line {line_no}: lists are not supported in parameter files"));
        }
        if let Some((parent_indent, key)) = pending_child.take() {
            if indent > parent_indent {
                stack.push((indent, Map::new(), Some(key)));
            } else {
                // `key:` with nothing below is null.
                stack.last_mut().unwrap().1.insert(key, Value::Null);
            }
        }
        while indent < stack.last().unwrap().0 {
            close_top(&mut stack);
        }
        if indent != stack.last().unwrap().0 {
            return Err(format!("line {line_no}: unexpected indentation"));
        }
        let (key, rest) = split_key(body).ok_or_else(|| format!("line {line_no}: expected `key: value`"))?;
        let key = unquote(key).map_err(|e| format!("line {line_no}: {e}"))?;
        if stack.last().unwrap().1.contains_key(&key) {
            return Err(format!("line {line_no}: duplicate key `{key}`"));
        }
        if rest.is_empty() {
            pending_child = Some((indent, key));
        } else {
            let v = scalar(rest).map_err(|e| format!("line {line_no}: {e}"))?;
            stack.last_mut().unwrap().1.insert(key, v);
        }
    }
    if let Some((_, key)) = pending_child {
        stack.last_mut().unwrap().1.insert(key, Value::Null);
    }
    while stack.len() > 1 {
        close_top(&mut stack);
    }
    Ok(Value::Object(stack.pop().unwrap().1))
}

fn close_top(stack: &mut Vec<(usize, Map<String, Value>, Option<String>)>) {
    let (_, map, key) = stack.pop().unwrap();
    stack.last_mut().unwrap().1.insert(key.unwrap(), Value::Object(map));
}

fn strip_comment(line: &str) -> &str {
    let (mut in_s, mut in_d) = (false, false);
    let mut prev = ' ';
    for (i, c) in line.char_indices() {
        match c {
            '\'' if !in_d => in_s = !in_s,
            '"' if !in_s => in_d = !in_d,
            '#' if !in_s && !in_d && prev.is_whitespace() => return &line[..i],
            _ => {}
        }
        prev = c;
    }
    line
}

/// `key: rest` (the colon must be followed by a space or the end of the line).
fn split_key(body: &str) -> Option<(&str, &str)> {
    let (mut in_s, mut in_d) = (false, false);
    for (i, c) in body.char_indices() {
        match c {
            '\'' if !in_d => in_s = !in_s,
            '"' if !in_s => in_d = !in_d,
            ':' if !in_s && !in_d => {
                let rest = &body[i + 1..];
                if rest.is_empty() || rest.starts_with(' ') {
                    return Some((body[..i].trim(), rest.trim()));
                }
            }
            _ => {}
        }
    }
    None
}

fn unquote(s: &str) -> Result<String, String> {
    if s.len() >= 2 && s.starts_with('"') && s.ends_with('"') {
        serde_json::from_str::<String>(s).map_err(|e| format!("bad double-quoted string {s}: {e}"))
    } else if s.len() >= 2 && s.starts_with('\'') && s.ends_with('\'') {
        Ok(s[1..s.len() - 1].replace("''", "'"))
    } else if s.starts_with(['"', '\'']) {
        Err(format!("unterminated string {s}"))
    } else {
        Ok(s.to_string())
    }
}

fn scalar(s: &str) -> Result<Value, String> {
    if s.starts_with(['"', '\'']) {
        return unquote(s).map(Value::String);
    }
    if s.starts_with(['[', '{', '&', '*', '!', '|', '>']) {
        return Err(format!("`{s}`: flow collections, anchors, tags and block scalars are not supported"));
    }
    Ok(match s {
        "~" | "null" | "Null" | "NULL" => Value::Null,
        "true" | "True" | "TRUE" => Value::Bool(true),
        "false" | "False" | "FALSE" => Value::Bool(false),
        _ => {
            if let Ok(i) = s.parse::<i64>() {
                Value::from(i)
            } else if let Some(f) = s.parse::<f64>().ok().filter(|f| f.is_finite()) {
                Value::from(f)
            } else {
                Value::String(s.to_string())
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_ros_layout() {
        let text = r#"
# a ROS 2 parameters file
vla_policy:
  ros__parameters:
    model_dir: /models/openvla-7b   # trailing comment
    device: "cuda:0"
    control_period: 0.25
    watchdog_timeout: 2
    frame_id: 'panda_link0'
    libero: true
    domain_id: 7
    warm_up_instruction: "pick up the black bowl"
"#;
        let o = ParamOverrides::from_value(parse_yaml_subset(text).unwrap()).unwrap();
        assert_eq!(o.model_dir.as_deref(), Some(Path::new("/models/openvla-7b")));
        assert_eq!(o.device.as_deref(), Some("cuda:0"));
        assert_eq!(o.control_period, Some(0.25));
        assert_eq!(o.watchdog_timeout, Some(2.0));
        assert_eq!(o.frame_id.as_deref(), Some("panda_link0"));
        assert_eq!(o.libero, Some(true));
        assert_eq!(o.domain_id, Some(7));
        let p = o.resolve(None).unwrap();
        assert_eq!(p.control_period, Duration::from_millis(250));
        assert_eq!(p.twist_topic, "/servo_node/delta_twist_cmds");
        assert_eq!(p.domain_id, 7);
        assert_eq!(p.warm_up_instruction.as_deref(), Some("pick up the black bowl"));
    }

    #[test]
    fn json_flat_and_precedence() {
        let o =
            ParamOverrides::from_value(serde_json::json!({"model_dir": "m", "velocity_scale": 0.5, "domain_id": 3}))
                .unwrap();
        let cli = ParamOverrides { velocity_scale: Some(2.0), ..Default::default() };
        let p = o.merged(cli).resolve(Some("9")).unwrap();
        assert_eq!(p.velocity_scale, 2.0);
        assert_eq!(p.domain_id, 3, "an explicit domain id beats ROS_DOMAIN_ID");
        let p = ParamOverrides { model_dir: Some("m".into()), ..Default::default() }.resolve(Some("9")).unwrap();
        assert_eq!(p.domain_id, 9);
        assert_eq!(p.action_timeout, None);
        assert_eq!(p.warm_up_instruction, None);
        let blank = ParamOverrides {
            model_dir: Some("m".into()),
            warm_up_instruction: Some("  ".into()),
            ..Default::default()
        };
        assert_eq!(blank.resolve(None).unwrap().warm_up_instruction, None, "blank: no warm-up");
    }

    #[test]
    fn rejects_bad_values() {
        let base = || ParamOverrides { model_dir: Some("m".into()), ..Default::default() };
        assert!(ParamOverrides::default().resolve(None).is_err(), "model_dir is required");
        assert!(ParamOverrides { control_period: Some(0.0), ..base() }.resolve(None).is_err());
        assert!(ParamOverrides { watchdog_timeout: Some(-1.0), ..base() }.resolve(None).is_err());
        assert!(ParamOverrides { velocity_scale: Some(f64::NAN), ..base() }.resolve(None).is_err());
        assert!(ParamOverrides { device: Some("tpu".into()), ..base() }.resolve(None).is_err());
        assert!(ParamOverrides { twist_topic: Some("/bad//name".into()), ..base() }.resolve(None).is_err());
        assert!(ParamOverrides { domain_id: Some(233), ..base() }.resolve(None).is_err());
        assert!(base().resolve(Some("x")).is_err());
        assert!(ParamOverrides::from_value(serde_json::json!({"modle_dir": "typo"})).is_err());
        assert!(parse_yaml_subset("a:\n  - 1\n").is_err());
        assert!(parse_yaml_subset("a: 1\na: 2\n").is_err());
        assert!(parse_yaml_subset("a:\n    b: 1\n  c: 2\n").is_err());
    }

    #[test]
    fn yaml_scalars() {
        let v = parse_yaml_subset("a: \"x # y\"\nb: it's\nc: 'q''s'\nd:\ne: 1e-3\nf: ~\n").unwrap();
        assert_eq!(v["a"], "x # y");
        assert_eq!(v["b"], "it's");
        assert_eq!(v["c"], "q's");
        assert!(v["d"].is_null());
        assert_eq!(v["e"], 0.001);
        assert!(v["f"].is_null());
    }
}
