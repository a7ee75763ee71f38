import { api, EP, requireLogin, say } from "./api.js";

const form = document.getElementById("password-form");
const msg = document.getElementById("password-msg");

async function main() {
  const me = await requireLogin();
  document.getElementById("user-name").textContent = me.name;
  form.username.value = me.name;  // for the browser's password manager
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const oldPw = form["old-password"].value, newPw = form["new-password"].value;
    if (newPw !== form["new-password-2"].value) { say(msg, "The two new passwords differ.", "err"); return; }
    if (newPw === oldPw) { say(msg, "The new password is the current one.", "err"); return; }
    say(msg, "Changing…");
    try {
      await api(EP.password, { method: "POST", body: { old_password: oldPw, new_password: newPw } });
      sessionStorage.removeItem("mns_csrf");
      location.replace("/login?changed=1");
    } catch (e) {
      const words = e.status === 401 ? "The current password is wrong."
        : e.status === 429 ? e.message : "Could not change the password: " + e.message;
      say(msg, words, "err");
      form["old-password"].value = "";
      form["old-password"].focus();
    }
  });
}

main().catch((e) => console.error(e));
