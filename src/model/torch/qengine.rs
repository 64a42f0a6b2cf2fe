//! libtorch's quantized engine (src/model/qengine.cpp), selected before a package loads.

use crate::model::ModelError;

extern "C" {
    /// src/model/qengine.cpp: 0 ok, 1 engine not supported by this libtorch, 2 exception.
    fn graspd_set_qengine(id: i32) -> i32;
}

/// Select the quantized engine before loading a package: int8 weights are packed for the
/// engine current at load time, and keep it (c10::QEngine numbering).
pub(super) fn set_quant_engine(name: &str) -> Result<(), ModelError> {
    let id = match name {
        "fbgemm" => 1,
        "qnnpack" => 2,
        "onednn" => 3,
        "x86" => 4,
        other => return Err(ModelError::Package(format!("unknown quant_engine `{other}`"))),
    };
    // SAFETY: a plain C function taking an int; it catches every C++ exception itself.
    match unsafe { graspd_set_qengine(id) } {
        0 => Ok(()),
        1 => Err(ModelError::Package(format!("this libtorch has no `{name}` quantized engine"))),
        _ => Err(ModelError::Package(format!("libtorch refused the `{name}` quantized engine"))),
    }
}
