//! finstack-ident: a lab's fin identified from what a run recorded ([`fit`]), and the
//! controller's gains tuned on that fitted twin ([`tune`]). Pure math over the model layer:
//! no clock, no IPC, no files; `finstack fit` and `finstack tune` (the ops layer) read the run
//! directory and write the results.

pub mod fit;
pub mod tune;
