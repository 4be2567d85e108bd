include!("../runtime/python_rpath.rs");
