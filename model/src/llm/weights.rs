//! Weight sources: GGUF files and HF safetensors, behind one interface keyed by logical names.
//!
//! The layer code asks for `TensorName::Q(3)` and never sees a file format; each source maps the
//! logical name to its own naming scheme (`blk.3.attn_q.weight` vs
//! `model.layers.3.self_attn.q_proj.weight`).

use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor, gguf_file};
use candle_core::{DType, Device, Tensor};

use super::config::{LlamaConfig, RopeVariant};
use super::error::{LlmError, Result};

/// How the projection matrices are held in memory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum WeightMode {
    /// Dequantize every matrix to f32 at load. Fastest on CPU here (candle's Q4_1 matmul has no
    /// SIMD path) at ~4× the memory of Q4_1: about 540 MB for SmolLM2-135M.
    #[default]
    F32,
    /// Keep the GGUF's quantized tensors (`QMatMul::QTensor`); matmuls quantize activations like
    /// llama.cpp does. Small but slow for Q4_1. Only for GGUF checkpoints.
    Quantized,
    /// Hold matrices as f16 (`QMatMul::TensorF16`); activations are cast for each matmul.
    F16,
    /// Round the projection matrices to bf16 and pack them in tiles; activations are rounded to
    /// bf16 per product, sums stay f32. Half the memory of f32; the products run on Intel AMX
    /// tiles ([`super::amx`], Sapphire Rapids or later with a kernel that grants them) or with
    /// AVX512-BF16 ([`super::dpbf16`], AMD Zen 4 and later, Cooper Lake); on a CPU with neither,
    /// loading fails with [`super::LlmError::Unsupported`].
    Bf16,
}

/// Logical tensor names of the llama architecture; `usize` is the block index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TensorName {
    /// Token embedding table, (vocab, d).
    TokenEmbedding,
    /// Final RMSNorm scale, (d).
    OutputNorm,
    /// LM head, (vocab, d); absent when tied to the embedding table.
    Output,
    /// RMSNorm scale before attention, (d).
    AttnNorm(usize),
    /// Query projection, (heads·head_dim, d).
    Q(usize),
    /// Key projection, (kv_heads·head_dim, d).
    K(usize),
    /// Value projection, (kv_heads·head_dim, d).
    V(usize),
    /// Attention output projection, (d, heads·head_dim).
    O(usize),
    /// RMSNorm scale before the MLP, (d).
    FfnNorm(usize),
    /// SwiGLU gate projection, (intermediate, d).
    Gate(usize),
    /// SwiGLU up projection, (intermediate, d).
    Up(usize),
    /// SwiGLU down projection, (d, intermediate).
    Down(usize),
}

impl TensorName {
    /// The name llama.cpp's converter writes into a GGUF file.
    pub fn gguf(self) -> String {
        match self {
            Self::TokenEmbedding => "token_embd.weight".into(),
            Self::OutputNorm => "output_norm.weight".into(),
            Self::Output => "output.weight".into(),
            Self::AttnNorm(l) => format!("blk.{l}.attn_norm.weight"),
            Self::Q(l) => format!("blk.{l}.attn_q.weight"),
            Self::K(l) => format!("blk.{l}.attn_k.weight"),
            Self::V(l) => format!("blk.{l}.attn_v.weight"),
            Self::O(l) => format!("blk.{l}.attn_output.weight"),
            Self::FfnNorm(l) => format!("blk.{l}.ffn_norm.weight"),
            Self::Gate(l) => format!("blk.{l}.ffn_gate.weight"),
            Self::Up(l) => format!("blk.{l}.ffn_up.weight"),
            Self::Down(l) => format!("blk.{l}.ffn_down.weight"),
        }
    }

    /// The name `transformers`' `LlamaForCausalLM` uses in safetensors checkpoints.
    pub fn hf(self) -> String {
        match self {
            Self::TokenEmbedding => "model.embed_tokens.weight".into(),
            Self::OutputNorm => "model.norm.weight".into(),
            Self::Output => "lm_head.weight".into(),
            Self::AttnNorm(l) => format!("model.layers.{l}.input_layernorm.weight"),
            Self::Q(l) => format!("model.layers.{l}.self_attn.q_proj.weight"),
            Self::K(l) => format!("model.layers.{l}.self_attn.k_proj.weight"),
            Self::V(l) => format!("model.layers.{l}.self_attn.v_proj.weight"),
            Self::O(l) => format!("model.layers.{l}.self_attn.o_proj.weight"),
            Self::FfnNorm(l) => format!("model.layers.{l}.post_attention_layernorm.weight"),
            Self::Gate(l) => format!("model.layers.{l}.mlp.gate_proj.weight"),
            Self::Up(l) => format!("model.layers.{l}.mlp.up_proj.weight"),
            Self::Down(l) => format!("model.layers.{l}.mlp.down_proj.weight"),
        }
    }

    /// Expected shape (rows = out features, cols = in features for matrices).
    pub fn shape(self, c: &LlamaConfig) -> Vec<usize> {
        let kv = c.num_kv_heads * c.head_dim;
        let q = c.num_heads * c.head_dim;
        match self {
            Self::TokenEmbedding | Self::Output => vec![c.vocab_size, c.hidden_size],
            Self::OutputNorm | Self::AttnNorm(_) | Self::FfnNorm(_) => vec![c.hidden_size],
            Self::Q(_) => vec![q, c.hidden_size],
            Self::K(_) | Self::V(_) => vec![kv, c.hidden_size],
            Self::O(_) => vec![c.hidden_size, q],
            Self::Gate(_) | Self::Up(_) => vec![c.intermediate_size, c.hidden_size],
            Self::Down(_) => vec![c.hidden_size, c.intermediate_size],
        }
    }
}

/// A checkpoint the model can pull its tensors from.
pub trait WeightSource {
    /// Short description for errors ("GGUF", "safetensors").
    fn kind(&self) -> &'static str;
    /// Rope layout the q/k rows of this source are stored for.
    fn rope(&self) -> RopeVariant;
    /// Whether the tensor exists (used for the optional `output.weight`).
    fn contains(&self, name: TensorName) -> bool;
    /// Shape of the tensor as stored, without loading its data.
    fn stored_shape(&self, name: TensorName) -> Result<Vec<usize>>;
    /// A projection matrix (out, in) held as `mode` says.
    fn matrix(&mut self, name: TensorName, mode: WeightMode) -> Result<QMatMul>;
    /// Any tensor as dense f32 (norm scales, the embedding table).
    fn dense_f32(&mut self, name: TensorName) -> Result<Tensor>;
}

/// Tensors of a GGUF file, read lazily from disk.
pub struct GgufWeights {
    path: PathBuf,
    content: gguf_file::Content,
    reader: BufReader<File>,
    device: Device,
}

impl GgufWeights {
    /// Parses the header and checks that every declared tensor lies inside the file, so a
    /// truncated download fails here with the first tensor it cuts, not halfway through loading.
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        let file = File::open(path).map_err(|source| LlmError::Open { path: path.to_path_buf(), source })?;
        let file_size = file.metadata().map_err(|source| LlmError::Read { path: path.to_path_buf(), source })?.len();
        let mut reader = BufReader::new(file);
        let content = gguf_file::Content::read(&mut reader)
            .map_err(|e| LlmError::InvalidGguf { path: path.to_path_buf(), reason: e.to_string() })?;
        let mut infos: Vec<_> = content.tensor_infos.iter().collect();
        infos.sort_by_key(|(_, info)| info.offset);
        for (name, info) in infos {
            let elems = info.shape.elem_count() as u64;
            let block = info.ggml_dtype.block_size() as u64;
            let bytes = elems / block * info.ggml_dtype.type_size() as u64;
            let end = content.tensor_data_offset.saturating_add(info.offset).saturating_add(bytes);
            if end > file_size {
                return Err(LlmError::Truncated {
                    path: path.to_path_buf(),
                    tensor: name.clone(),
                    needed: end,
                    file_size,
                });
            }
        }
        Ok(Self { path: path.to_path_buf(), content, reader, device: device.clone() })
    }

    /// GGUF metadata (model hyper-parameters, tokenizer tables, chat template).
    pub fn metadata(&self) -> &HashMap<String, gguf_file::Value> {
        &self.content.metadata
    }

    /// The model's hyper-parameters: the `llama.*` metadata, the vocabulary size from the
    /// token embedding's stored shape.
    pub fn llama_config(&self) -> Result<LlamaConfig> {
        let embd_shape = self.stored_shape(TensorName::TokenEmbedding)?;
        let vocab_size = *embd_shape.first().ok_or(LlmError::TensorShape {
            name: TensorName::TokenEmbedding.gguf(),
            found: embd_shape.clone(),
            expected: vec![0, 0],
        })?;
        LlamaConfig::from_gguf_metadata(self.metadata(), vocab_size)
    }

    fn qtensor(&mut self, name: TensorName) -> Result<QTensor> {
        let key = name.gguf();
        if !self.content.tensor_infos.contains_key(&key) {
            return Err(LlmError::MissingTensor { name: key });
        }
        self.content
            .tensor(&mut self.reader, &key, &self.device)
            .map_err(|e| LlmError::InvalidGguf { path: self.path.clone(), reason: format!("tensor '{key}': {e}") })
    }
}

impl WeightSource for GgufWeights {
    fn kind(&self) -> &'static str {
        "GGUF"
    }

    fn rope(&self) -> RopeVariant {
        RopeVariant::Interleaved
    }

    fn contains(&self, name: TensorName) -> bool {
        self.content.tensor_infos.contains_key(&name.gguf())
    }

    fn stored_shape(&self, name: TensorName) -> Result<Vec<usize>> {
        let key = name.gguf();
        self.content
            .tensor_infos
            .get(&key)
            .map(|info| info.shape.dims().to_vec())
            .ok_or(LlmError::MissingTensor { name: key })
    }

    fn matrix(&mut self, name: TensorName, mode: WeightMode) -> Result<QMatMul> {
        let qt = self.qtensor(name)?;
        let already_dense = matches!(qt.dtype(), GgmlDType::F32 | GgmlDType::F16 | GgmlDType::BF16);
        Ok(match mode {
            // Dense storage has nothing to gain from the quantized kernel path.
            WeightMode::Quantized if !already_dense && !odd_block_rows(&qt) => QMatMul::QTensor(Arc::new(qt)),
            // Bf16: the projection packs the f32 matrix itself (`Linear::tiles`).
            WeightMode::Quantized | WeightMode::F32 | WeightMode::Bf16 => QMatMul::Tensor(qt.dequantize(&self.device)?),
            WeightMode::F16 => QMatMul::TensorF16(qt.dequantize_f16(&self.device)?),
        })
    }

    fn dense_f32(&mut self, name: TensorName) -> Result<Tensor> {
        Ok(self.qtensor(name)?.dequantize(&self.device)?)
    }
}

/// Whether candle's quantized dot product would refuse `qt`'s rows: its Q4_1, Q5_0 and Q5_1
/// kernels take blocks in pairs, as ggml's do, and assert (in debug builds) that a row holds an
/// even number of them. Such a matrix runs dequantized instead; the result is the same.
fn odd_block_rows(qt: &QTensor) -> bool {
    let pairs_only = matches!(qt.dtype(), GgmlDType::Q4_1 | GgmlDType::Q5_0 | GgmlDType::Q5_1);
    let row = qt.shape().dims().last().copied().unwrap_or(0);
    pairs_only && !(row / qt.dtype().block_size()).is_multiple_of(2)
}

/// Tensors of one or more HF safetensors files, all loaded into memory.
pub struct SafetensorsWeights {
    tensors: HashMap<String, Tensor>,
}

impl SafetensorsWeights {
    /// Loads every `*.safetensors` file given; a directory stands for all such files in it.
    pub fn open(paths: &[PathBuf], device: &Device) -> Result<Self> {
        let mut files = Vec::new();
        for path in paths {
            if path.is_dir() {
                let entries =
                    std::fs::read_dir(path).map_err(|source| LlmError::Open { path: path.clone(), source })?;
                let mut found: Vec<PathBuf> = entries
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|ext| ext == "safetensors"))
                    .collect();
                found.sort();
                if found.is_empty() {
                    return Err(LlmError::Open {
                        path: path.clone(),
                        source: std::io::Error::new(
                            std::io::ErrorKind::NotFound,
                            "no *.safetensors files in directory",
                        ),
                    });
                }
                files.extend(found);
            } else {
                files.push(path.clone());
            }
        }
        let mut tensors = HashMap::new();
        for file in files {
            let bytes = std::fs::read(&file).map_err(|source| LlmError::Open { path: file.clone(), source })?;
            let loaded = candle_core::safetensors::load_buffer(&bytes, device)
                .map_err(|e| LlmError::InvalidSafetensors { path: file.clone(), reason: e.to_string() })?;
            tensors.extend(loaded);
        }
        Ok(Self { tensors })
    }

    /// Wraps tensors already in memory (keyed by HF names).
    pub fn from_tensors(tensors: HashMap<String, Tensor>) -> Self {
        Self { tensors }
    }

    fn get(&self, name: TensorName) -> Result<&Tensor> {
        let key = name.hf();
        self.tensors.get(&key).ok_or(LlmError::MissingTensor { name: key })
    }
}

impl WeightSource for SafetensorsWeights {
    fn kind(&self) -> &'static str {
        "safetensors"
    }

    fn rope(&self) -> RopeVariant {
        RopeVariant::RotateHalf
    }

    fn contains(&self, name: TensorName) -> bool {
        self.tensors.contains_key(&name.hf())
    }

    fn stored_shape(&self, name: TensorName) -> Result<Vec<usize>> {
        Ok(self.get(name)?.dims().to_vec())
    }

    fn matrix(&mut self, name: TensorName, mode: WeightMode) -> Result<QMatMul> {
        dense_matrix(self.get(name)?, mode, "safetensors")
    }

    fn dense_f32(&mut self, name: TensorName) -> Result<Tensor> {
        Ok(self.get(name)?.to_dtype(DType::F32)?)
    }
}

/// A dense stored matrix held as `mode` says; quantizing at load is not offered (`source_kind`
/// names the source in the error).
fn dense_matrix(t: &Tensor, mode: WeightMode, source_kind: &'static str) -> Result<QMatMul> {
    match mode {
        WeightMode::F32 | WeightMode::Bf16 => Ok(QMatMul::Tensor(t.to_dtype(DType::F32)?)),
        WeightMode::F16 => Ok(QMatMul::TensorF16(t.to_dtype(DType::F16)?)),
        WeightMode::Quantized => Err(LlmError::UnsupportedWeightMode { mode, source_kind }),
    }
}

/// A checkpoint held in memory, by tensor name (tests, and weights with merged LoRA adapters).
#[derive(Debug, Clone)]
pub struct MemoryWeights {
    tensors: std::collections::HashMap<TensorName, Tensor>,
    rope: RopeVariant,
}

impl MemoryWeights {
    /// An empty checkpoint whose q/k rows are stored for `rope`.
    pub fn new(rope: RopeVariant) -> Self {
        Self { tensors: std::collections::HashMap::new(), rope }
    }

    /// Adds or replaces one tensor.
    pub fn insert(&mut self, name: TensorName, tensor: Tensor) {
        self.tensors.insert(name, tensor);
    }

    fn get(&self, name: TensorName) -> Result<&Tensor> {
        self.tensors.get(&name).ok_or_else(|| LlmError::MissingTensor { name: name.hf() })
    }
}

impl WeightSource for MemoryWeights {
    fn kind(&self) -> &'static str {
        "memory"
    }

    fn rope(&self) -> RopeVariant {
        self.rope
    }

    fn contains(&self, name: TensorName) -> bool {
        self.tensors.contains_key(&name)
    }

    fn stored_shape(&self, name: TensorName) -> Result<Vec<usize>> {
        Ok(self.get(name)?.dims().to_vec())
    }

    fn matrix(&mut self, name: TensorName, mode: WeightMode) -> Result<QMatMul> {
        dense_matrix(self.get(name)?, mode, "memory")
    }

    fn dense_f32(&mut self, name: TensorName) -> Result<Tensor> {
        Ok(self.get(name)?.to_dtype(DType::F32)?)
    }
}

/// Reorders the rows of an HF q or k projection (out = heads·head_dim, in) into llama.cpp's GGUF
/// layout: inside each head, row 2i takes HF row i and row 2i+1 takes HF row i + head_dim/2, so
/// interleaved rope on the result rotates exactly the pairs that rotate-half rope rotates on the
/// original. Attention scores are unchanged because q and k get the same permutation.
///
/// `weight`: (n_heads·head_dim, in) → same shape.
pub fn permute_qk_hf_to_gguf(weight: &Tensor, n_heads: usize) -> Result<Tensor> {
    let (rows, cols) = weight.dims2()?;
    if n_heads == 0 || !rows.is_multiple_of(2 * n_heads) {
        return Err(LlmError::InputShape { found: vec![rows, cols], expected: "rows divisible by 2 · n_heads" });
    }
    let half = rows / n_heads / 2;
    // (heads, 2, half, in) → swap the pair axis inside → (heads, half, 2, in).
    Ok(weight.reshape((n_heads, 2, half, cols))?.transpose(1, 2)?.contiguous()?.reshape((rows, cols))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permutation_interleaves_halves_per_head() {
        // 2 heads of head_dim 4, one input column holding the row index.
        let rows: Vec<f32> = (0..8).map(|r| r as f32).collect();
        let w = Tensor::from_vec(rows, (8, 1), &Device::Cpu).unwrap();
        let p = permute_qk_hf_to_gguf(&w, 2).unwrap();
        let got: Vec<f32> = p.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got, vec![0., 2., 1., 3., 4., 6., 5., 7.]);
    }

    #[test]
    fn permutation_rejects_odd_rows() {
        let w = Tensor::zeros((6, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(permute_qk_hf_to_gguf(&w, 2).is_err());
    }

    #[test]
    fn names_follow_both_conventions() {
        assert_eq!(TensorName::K(7).gguf(), "blk.7.attn_k.weight");
        assert_eq!(TensorName::Down(2).hf(), "model.layers.2.mlp.down_proj.weight");
    }
}
