//! The multimodal prompt (paper §4.1, fact sheet §4.1) in ChatML for the instruct model.
//!
//! ```text
//! <|im_start|>system\n{ROLE_LINE}<|im_end|>\n<|im_start|>user\nEnvironment: <map>   ← prefix (cached)
//! [k map-token embeddings]                                                          ← spliced
//! </map>\n\nNavigation instructions: {instruction}\n\n{TASK_LINE}<|im_end|>\n
//! <|im_start|>assistant\n<|im_end|>                                                 ← suffix
//! ```
//!
//! - Map tokens are not vocabulary tokens. The text is tokenized in two segments (prefix and
//!   suffix), and the scene encoder's adapted embeddings are spliced between them, i.e. right
//!   after the text `<map>`. `<map>` and `</map>` stay ordinary text (a few BPE tokens each) that
//!   bracket the embeddings; the reference adds them to the vocabulary instead, which would give
//!   us two untrained embedding rows. Because the segments are tokenized separately, no BPE merge
//!   crosses a splice point.
//! - The prefix is everything before the first varying element (the map tokens), so its KV cache
//!   is computed once per process and reused by every refresh.
//! - Read-out token: the reference appends Llama-2's EOS after the (empty) answer and takes the
//!   post-norm hidden state at that EOS. The ChatML analogue is an empty assistant turn closed by
//!   its end token `<|im_end|>` (SmolLM2's EOS); the suffix always ends with it, so the feature is
//!   read at the last position.

use super::error::{FeatureError, Result};
use crate::llm::LlmTokenizer;

/// System turn: who the model is and what it receives.
pub const ROLE_LINE: &str = "You are the driver of an autonomous car. You are given information about the \
                             environment: the ego car, the agents around it and the map.";
/// Opens the map section; the map embeddings follow it directly.
pub const MAP_OPEN: &str = "<map>";
/// Closes the map section; starts the suffix.
pub const MAP_CLOSE: &str = "</map>";
/// The task sentence after the navigation instructions. Short on purpose: it comes after the
/// map, so every token of it is recomputed at every refresh (the first wording, "Understand
/// the environment and the navigation instructions, and predict the future waypoints of the
/// ego car.", cost 10 tokens more: 58 instead of 48 after the map, about 30 ms per refresh on one
/// core).
pub const TASK_LINE: &str = "Predict the ego car's future waypoints.";
/// Used when the instruction text is empty or blank (the reference's empty-path fallback).
pub const EMPTY_INSTRUCTION: &str = "Keep going.";
/// The token whose hidden state is read out (see the module docs).
pub const READOUT_TOKEN: &str = "<|im_end|>";

/// The fixed prompt text up to and including `<map>`.
pub fn prefix_text() -> String {
    format!("<|im_start|>system\n{ROLE_LINE}<|im_end|>\n<|im_start|>user\nEnvironment: {MAP_OPEN}")
}

/// The prompt text after the map embeddings, for an already checked instruction.
pub fn suffix_text(instruction: &str) -> String {
    let instruction = if instruction.trim().is_empty() { EMPTY_INSTRUCTION } else { instruction };
    format!(
        "{MAP_CLOSE}\n\nNavigation instructions: {instruction}\n\n{TASK_LINE}<|im_end|>\n<|im_start|>assistant\n\
         {READOUT_TOKEN}"
    )
}

/// The Planning-QA suffix after the map embeddings: the question in place of the navigation
/// text, then the assistant turn that the answer fills.
///
/// ```text
/// </map>\n\n{question}<|im_end|>\n<|im_start|>assistant\n      ← question ids
/// {answer}<|im_end|>                                              ← answer ids (the LM loss)
/// ```
///
/// The prefix is the feature prompt's, so a QA step reuses the daemon's cached prefix and map
/// splice unchanged.
pub fn qa_question_text(question: &str) -> String {
    format!("{MAP_CLOSE}\n\n{question}<|im_end|>\n<|im_start|>assistant\n")
}

/// The answer turn of a Planning-QA sample (see [`qa_question_text`]).
pub fn qa_answer_text(answer: &str) -> String {
    format!("{answer}{READOUT_TOKEN}")
}

/// Tokenizes the prompt segments and guards the instruction text.
#[derive(Debug, Clone)]
pub struct PromptBuilder {
    tokenizer: LlmTokenizer,
    prefix_ids: Vec<u32>,
    readout_id: u32,
    max_instruction_bytes: usize,
    /// Special-token strings of the vocabulary (`<|im_start|>`, ...), refused in instructions.
    control_tokens: Vec<String>,
}

impl PromptBuilder {
    /// `max_instruction_bytes`: longest instruction accepted (UTF-8 bytes).
    pub fn new(tokenizer: LlmTokenizer, max_instruction_bytes: usize) -> Result<Self> {
        let readout_id = tokenizer
            .token_id(READOUT_TOKEN)
            .ok_or_else(|| FeatureError::Prompt(format!("the vocabulary has no {READOUT_TOKEN} token")))?;
        let prefix_ids = tokenizer.encode(&prefix_text())?;
        let mut control_tokens: Vec<String> = tokenizer
            .inner()
            .get_added_tokens_decoder()
            .values()
            .filter(|t| t.special && !t.content.is_empty())
            .map(|t| t.content.clone())
            .collect();
        control_tokens.sort();
        Ok(Self { tokenizer, prefix_ids, readout_id, max_instruction_bytes, control_tokens })
    }

    /// Token ids of the cacheable prefix (ends with the text `<map>`).
    pub fn prefix_ids(&self) -> &[u32] {
        &self.prefix_ids
    }

    /// Id of the read-out token, the last id of every suffix.
    pub fn readout_id(&self) -> u32 {
        self.readout_id
    }

    /// The tokenizer every segment is encoded with.
    pub fn tokenizer(&self) -> &LlmTokenizer {
        &self.tokenizer
    }

    /// Longest instruction [`Self::check_instruction`] accepts (UTF-8 bytes).
    pub fn max_instruction_bytes(&self) -> usize {
        self.max_instruction_bytes
    }

    /// Rejects instructions that are too long or that contain a control token: operator text is
    /// put into the prompt verbatim, and `<|im_end|>` inside it would end the user turn early.
    pub fn check_instruction(&self, instruction: &str) -> Result<()> {
        if instruction.len() > self.max_instruction_bytes {
            return Err(FeatureError::InstructionTooLong { bytes: instruction.len(), max: self.max_instruction_bytes });
        }
        if let Some(token) = self.control_tokens.iter().find(|t| instruction.contains(t.as_str())) {
            return Err(FeatureError::ControlTokenInInstruction { token: token.clone() });
        }
        Ok(())
    }

    /// Token ids of a Planning-QA sample after the map: `(question, answer)`, tokenized as two
    /// segments so that no BPE merge crosses into the answer; the answer ends with
    /// [`Self::readout_id`] (the model learns to close its turn). Control tokens in either text
    /// are refused, as in instructions.
    pub fn qa_ids(&self, question: &str, answer: &str) -> Result<(Vec<u32>, Vec<u32>)> {
        if let Some(token) = self.control_tokens.iter().find(|t| answer.contains(t.as_str())) {
            return Err(FeatureError::ControlTokenInInstruction { token: token.clone() });
        }
        let question_ids = self.qa_question_ids(question)?;
        let answer_ids = self.tokenizer.encode(&qa_answer_text(answer))?;
        if answer_ids.last() != Some(&self.readout_id) {
            return Err(FeatureError::Prompt(format!("the answer does not end with {READOUT_TOKEN}")));
        }
        Ok((question_ids, answer_ids))
    }

    /// Token ids of a Planning-QA question after the map (the first half of [`Self::qa_ids`]).
    pub fn qa_question_ids(&self, question: &str) -> Result<Vec<u32>> {
        if let Some(token) = self.control_tokens.iter().find(|t| question.contains(t.as_str())) {
            return Err(FeatureError::ControlTokenInInstruction { token: token.clone() });
        }
        Ok(self.tokenizer.encode(&qa_question_text(question))?)
    }

    /// Token ids of the suffix for `instruction`; the last id is [`Self::readout_id`].
    pub fn suffix_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        self.check_instruction(instruction)?;
        let ids = self.tokenizer.encode(&suffix_text(instruction))?;
        if ids.last() != Some(&self.readout_id) {
            return Err(FeatureError::Prompt(format!("the suffix does not end with {READOUT_TOKEN}")));
        }
        Ok(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn template_shape() {
        let prefix = prefix_text();
        assert!(prefix.starts_with("<|im_start|>system\n"));
        assert!(prefix.ends_with("Environment: <map>"));
        let suffix = suffix_text("turn left in 12.3 meters. ");
        assert!(suffix.starts_with("</map>\n\nNavigation instructions: turn left in 12.3 meters. \n\n"));
        assert!(suffix.ends_with("<|im_start|>assistant\n<|im_end|>"));
        assert!(suffix_text("  ").contains(EMPTY_INSTRUCTION));
    }
}
