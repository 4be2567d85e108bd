//! The message types: one type per fact that crosses the wire, one file per conversation.

mod artefacts;
mod experience;
mod learner;
mod tensor;
mod work;

pub use artefacts::*;
pub use experience::*;
pub use learner::*;
pub use tensor::*;
pub use work::*;
